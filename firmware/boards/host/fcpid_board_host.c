/* fcpid_board_host.c: the board layer on a host, for tests and the simulated drives: the
 * drive's flash region is an array with NOR semantics, and a power cut can be injected after
 * any number of bytes erased or programmed, as firmware_sim/flash.py's Flash.power_cut_after
 * does. After the cut every flash operation fails, so the code above stops changing the flash
 * where a real drive would have stopped running. Several boards (one per simulated axis):
 * fcpid_host_board_select chooses the one the board layer's calls reach. */
#include "fcpid_board.h"
#include "fcpid_flash_layout.h"

#define FCPID_BOARD_POWER_LOST (-2)
#define HOST_BOARDS 16u

typedef void (*host_random_t)(uint8_t *out, uint32_t length);

typedef struct host_board {
    uint8_t flash[FCPID_FLASH_SIZE];
    int32_t changed;          /* set by every erase and program: the host copies it out */
    int32_t cut_armed;        /* 0: no cut (a board starts so) */
    int64_t bytes_before_cut;
    int32_t power_lost;
    host_random_t random_source;
} host_board_t;

static host_board_t boards[HOST_BOARDS];
static host_board_t *board = &boards[0];

const uint32_t fcpid_host_boards = HOST_BOARDS;

/* Make board index the one the board layer's calls reach; 0 for an index beyond them. */
int32_t fcpid_host_board_select(uint32_t index)
{
    if (index >= HOST_BOARDS) {
        return 0;
    }
    board = &boards[index];
    return 1;
}

uint8_t *fcpid_host_board_flash(void) { return board->flash; }

int32_t fcpid_host_board_take_changed(void)
{
    int32_t was = board->changed;
    board->changed = 0;
    return was;
}

void fcpid_host_board_power_cut_after(int64_t bytes)
{
    board->cut_armed = bytes >= 0;
    board->bytes_before_cut = bytes;
    board->power_lost = 0;
}

int32_t fcpid_host_board_power_lost(void) { return board->power_lost; }

static int32_t spend(void)
{
    if (board->power_lost) {
        return 0;
    }
    if (board->cut_armed) {
        if (board->bytes_before_cut == 0) {
            board->power_lost = 1;
            return 0;
        }
        board->bytes_before_cut--;
    }
    return 1;
}

const uint8_t *fcpid_board_flash(void) { return board->flash; }

/* The host board's random source is the test's (a seeded one makes a run repeatable);
 * without one it fails, and a seed request is refused. */
void fcpid_host_board_set_random(host_random_t source) { board->random_source = source; }

int32_t fcpid_board_random(uint8_t *out, uint32_t length)
{
    if (board->random_source == 0) {
        return FCPID_BOARD_RANDOM_ERROR;
    }
    board->random_source(out, length);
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
        board->flash[i] = 0xFFu;
        board->changed = 1;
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
        board->flash[offset + i] &= i < length ? data[i] : 0xFFu;
        board->changed = 1;
    }
    return FCPID_BOARD_OK;
}
