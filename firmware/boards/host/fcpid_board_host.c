/* fcpid_board_host.c: the board layer on a host, for tests: the drive's flash region is an
 * array with NOR semantics, and a power cut can be injected after any number of bytes erased
 * or programmed, as firmware_sim/flash.py's Flash.power_cut_after does. After the cut every
 * flash operation fails, so the code above stops changing the flash where a real drive would
 * have stopped running. */
#include "fcpid_board.h"
#include "fcpid_flash_layout.h"

#define FCPID_BOARD_POWER_LOST (-2)

static uint8_t flash[FCPID_FLASH_SIZE];
static int32_t changed; /* set by every erase and program: the host copies the flash out */
static int64_t bytes_before_cut = -1; /* -1: no cut armed */
static int32_t power_lost;

uint8_t *fcpid_host_board_flash(void) { return flash; }

int32_t fcpid_host_board_take_changed(void)
{
    int32_t was = changed;
    changed = 0;
    return was;
}

void fcpid_host_board_power_cut_after(int64_t bytes)
{
    bytes_before_cut = bytes;
    power_lost = 0;
}

int32_t fcpid_host_board_power_lost(void) { return power_lost; }

static int32_t spend(void)
{
    if (power_lost) {
        return 0;
    }
    if (bytes_before_cut >= 0) {
        if (bytes_before_cut == 0) {
            power_lost = 1;
            return 0;
        }
        bytes_before_cut--;
    }
    return 1;
}

const uint8_t *fcpid_board_flash(void) { return flash; }

/* The host board's random source is the test's (a seeded one makes a run repeatable);
 * without one it fails, and a seed request is refused. */
typedef void (*host_random_t)(uint8_t *out, uint32_t length);
static host_random_t random_source;

void fcpid_host_board_set_random(host_random_t source) { random_source = source; }

int32_t fcpid_board_random(uint8_t *out, uint32_t length)
{
    if (random_source == 0) {
        return FCPID_BOARD_RANDOM_ERROR;
    }
    random_source(out, length);
    return FCPID_BOARD_OK;
}

int32_t fcpid_board_flash_erase(uint32_t sector)
{
    if (sector >= FCPID_FLASH_SIZE / FCPID_FLASH_SECTOR_SIZE) {
        return FCPID_BOARD_FLASH_ERROR;
    }
    for (uint32_t i = sector * FCPID_FLASH_SECTOR_SIZE;
         i < (sector + 1u) * FCPID_FLASH_SECTOR_SIZE; i++) {
        if (!spend()) {
            return FCPID_BOARD_POWER_LOST;
        }
        flash[i] = 0xFFu;
        changed = 1;
    }
    return FCPID_BOARD_OK;
}

int32_t fcpid_board_flash_program(uint32_t offset, const uint8_t *data, uint32_t length)
{
    uint32_t padded = (length + FCPID_FLASH_WRITE_UNIT - 1u) / FCPID_FLASH_WRITE_UNIT
                      * FCPID_FLASH_WRITE_UNIT;
    if (offset % FCPID_FLASH_WRITE_UNIT != 0u || offset > FCPID_FLASH_SIZE
        || padded > FCPID_FLASH_SIZE - offset) {
        return FCPID_BOARD_FLASH_ERROR;
    }
    for (uint32_t i = 0; i < padded; i++) {
        if (!spend()) {
            return FCPID_BOARD_POWER_LOST;
        }
        flash[offset + i] &= i < length ? data[i] : 0xFFu;
        changed = 1;
    }
    return FCPID_BOARD_OK;
}
