/* fcpid_board_stm32g4.c: the board layer (fcpid_board.h) for an STM32G474, written against
 * the registers of its reference manual (RM0440, section 3.7: embedded flash memory), in
 * single-bank mode (DBANK = 0: 4 KiB pages, one FCPID_FLASH_SECTOR_SIZE sector each) with
 * 64-bit (double-word) programming, FCPID_FLASH_WRITE_UNIT. ST ships the part with DBANK = 1;
 * the option bit is cleared once when the bootloader is put on (docs/firmware.md), and a
 * part still in dual-bank mode has every erase and program refused here. The emulated board of the tests
 * (firmware/stm32g4.py) models these registers, so this file runs there as on the part. */
#include "fcpid_board.h"
#include "fcpid_flash_layout.h"

#define FLASH_REGISTERS 0x40022000u
#define FLASH_KEYR (*(volatile uint32_t *)(FLASH_REGISTERS + 0x08u))
#define FLASH_SR (*(volatile uint32_t *)(FLASH_REGISTERS + 0x10u))
#define FLASH_CR (*(volatile uint32_t *)(FLASH_REGISTERS + 0x14u))
#define FLASH_OPTR (*(volatile uint32_t *)(FLASH_REGISTERS + 0x20u))

#define FLASH_KEY1 0x45670123u
#define FLASH_KEY2 0xCDEF89ABu
#define FLASH_SR_EOP (1u << 0)
#define FLASH_SR_ERRORS 0xC3FAu /* OPERR PROGERR WRPERR PGAERR SIZERR PGSERR MISERR FASTERR
                                   RDERR OPTVERR */
#define FLASH_SR_BSY (1u << 16)
#define FLASH_CR_PG (1u << 0)
#define FLASH_CR_PER (1u << 1)
#define FLASH_CR_PNB_SHIFT 3u
#define FLASH_CR_PNB_MASK (0x7Fu << FLASH_CR_PNB_SHIFT)
#define FLASH_CR_STRT (1u << 16)
#define FLASH_CR_LOCK (1u << 31)
#define FLASH_OPTR_DBANK (1u << 22) /* 1: dual bank, 2 KiB pages (ST's factory setting) */
#define FLASH_PAGE_SIZE 4096u
#define FLASH_BASE 0x08000000u

#define RCC_REGISTERS 0x40021000u
#define RCC_AHB2ENR (*(volatile uint32_t *)(RCC_REGISTERS + 0x4Cu))
#define RCC_CRRCR (*(volatile uint32_t *)(RCC_REGISTERS + 0x98u))
#define RCC_AHB2ENR_RNGEN (1u << 26)
#define RCC_CRRCR_HSI48ON (1u << 0)
#define RCC_CRRCR_HSI48RDY (1u << 1)
#define RNG_REGISTERS 0x50060800u /* RM0440 section 26: the true random number generator */
#define RNG_CR (*(volatile uint32_t *)(RNG_REGISTERS + 0x00u))
#define RNG_SR (*(volatile uint32_t *)(RNG_REGISTERS + 0x04u))
#define RNG_DR (*(volatile uint32_t *)(RNG_REGISTERS + 0x08u))
#define RNG_CR_RNGEN (1u << 2)
#define RNG_SR_DRDY (1u << 0)
#define RNG_SR_CECS (1u << 1)
#define RNG_SR_SECS (1u << 2)
#define RNG_SR_CEIS (1u << 5)
#define RNG_SR_SEIS (1u << 6)

extern const uint8_t __drive_flash[];

/* Loops that wait for the controller end after this many polls: a stuck controller is an
 * error, never a hang (a page erase takes about 22 ms, a poll well under a microsecond). */
#define FLASH_POLL_LIMIT 50000000u

const uint8_t *fcpid_board_flash(void) { return __drive_flash; }

static void flash_unlock(void)
{
    if (FLASH_CR & FLASH_CR_LOCK) {
        FLASH_KEYR = FLASH_KEY1;
        FLASH_KEYR = FLASH_KEY2;
    }
}

static void flash_lock(void) { FLASH_CR |= FLASH_CR_LOCK; }

/* Wait until the controller is idle; clear and report what the operation left. */
static int32_t flash_wait(void)
{
    uint32_t status;
    for (uint32_t polls = 0; FLASH_SR & FLASH_SR_BSY; polls++) {
        if (polls >= FLASH_POLL_LIMIT) {
            return FCPID_BOARD_FLASH_ERROR;
        }
    }
    status = FLASH_SR;
    FLASH_SR = status & (FLASH_SR_ERRORS | FLASH_SR_EOP); /* write 1 to clear */
    return (status & FLASH_SR_ERRORS) != 0u ? FCPID_BOARD_FLASH_ERROR : FCPID_BOARD_OK;
}

/* Before an operation: unlocked, idle, and no flag left from before (a flag a reset or an
 * earlier operation left, such as OPTVERR at power-on, is not this operation's failure).
 * Refused on a part in dual-bank mode, whose pages are not the layout's sectors. */
static int32_t flash_prepare(void)
{
    if (FLASH_OPTR & FLASH_OPTR_DBANK) {
        return FCPID_BOARD_FLASH_ERROR;
    }
    flash_unlock();
    (void)flash_wait();
    return FCPID_BOARD_OK;
}

static uint32_t region_page(void)
{
    return ((uint32_t)(uintptr_t)__drive_flash - FLASH_BASE) / FLASH_PAGE_SIZE;
}

int32_t fcpid_board_flash_erase(uint32_t sector)
{
    int32_t status;
    if (sector >= FCPID_FLASH_SIZE / FCPID_FLASH_SECTOR_SIZE) {
        return FCPID_BOARD_FLASH_ERROR;
    }
    status = flash_prepare();
    if (status == FCPID_BOARD_OK) {
        FLASH_CR = (FLASH_CR & ~(FLASH_CR_PNB_MASK | FLASH_CR_PG)) | FLASH_CR_PER
                   | ((region_page() + sector) << FLASH_CR_PNB_SHIFT);
        FLASH_CR |= FLASH_CR_STRT;
        status = flash_wait();
        FLASH_CR &= ~FLASH_CR_PER;
    }
    flash_lock();
    return status;
}

static uint32_t padded_word(const uint8_t *data, uint32_t length, uint32_t at)
{
    uint32_t word = 0;
    for (uint32_t i = 0; i < 4u; i++) {
        uint32_t byte = at + i < length ? data[at + i] : 0xFFu;
        word |= byte << (8u * i);
    }
    return word;
}

int32_t fcpid_board_flash_program(uint32_t offset, const uint8_t *data, uint32_t length)
{
    int32_t status;
    uint32_t padded = (length + FCPID_FLASH_WRITE_UNIT - 1u) / FCPID_FLASH_WRITE_UNIT
                      * FCPID_FLASH_WRITE_UNIT;
    if (offset % FCPID_FLASH_WRITE_UNIT != 0u || offset > FCPID_FLASH_SIZE
        || padded > FCPID_FLASH_SIZE - offset) {
        return FCPID_BOARD_FLASH_ERROR;
    }
    status = flash_prepare();
    if (status != FCPID_BOARD_OK) {
        return status;
    }
    FLASH_CR = (FLASH_CR & ~FLASH_CR_PER) | FLASH_CR_PG;
    for (uint32_t at = 0; at < padded && status == FCPID_BOARD_OK;
         at += FCPID_FLASH_WRITE_UNIT) {
        volatile uint32_t *target = (volatile uint32_t *)(uintptr_t)(
            (uint32_t)(uintptr_t)__drive_flash + offset + at);
        target[0] = padded_word(data, length, at);      /* a double word: the first word, */
        target[1] = padded_word(data, length, at + 4u); /* then the second starts it */
        status = flash_wait();
    }
    FLASH_CR &= ~FLASH_CR_PG;
    flash_lock();
    return status;
}

/* The RNG runs from HSI48: start the oscillator, clock the peripheral, enable it. */
static int32_t rng_start(void)
{
    RCC_CRRCR |= RCC_CRRCR_HSI48ON;
    for (uint32_t polls = 0; !(RCC_CRRCR & RCC_CRRCR_HSI48RDY); polls++) {
        if (polls >= FLASH_POLL_LIMIT) {
            return FCPID_BOARD_RANDOM_ERROR;
        }
    }
    RCC_AHB2ENR |= RCC_AHB2ENR_RNGEN;
    RNG_CR |= RNG_CR_RNGEN;
    return FCPID_BOARD_OK;
}

int32_t fcpid_board_random(uint8_t *out, uint32_t length)
{
    if (!(RNG_CR & RNG_CR_RNGEN) && rng_start() != FCPID_BOARD_OK) {
        return FCPID_BOARD_RANDOM_ERROR;
    }
    for (uint32_t at = 0; at < length; at += 4u) {
        uint32_t word;
        uint32_t polls = 0;
        while (!(RNG_SR & RNG_SR_DRDY)) {
            if (RNG_SR & (RNG_SR_SECS | RNG_SR_CECS) || ++polls >= FLASH_POLL_LIMIT) {
                break;
            }
        }
        if (!(RNG_SR & RNG_SR_DRDY) || RNG_SR & (RNG_SR_SECS | RNG_SR_CECS | RNG_SR_SEIS)) {
            /* a seed or clock error (RM0440 26.3.7): clear it, restart the generator, and
               refuse: the caller asks again rather than use a doubtful value */
            RNG_SR = ~(RNG_SR_SEIS | RNG_SR_CEIS) & RNG_SR;
            RNG_CR &= ~RNG_CR_RNGEN;
            RNG_CR |= RNG_CR_RNGEN;
            return FCPID_BOARD_RANDOM_ERROR;
        }
        word = RNG_DR;
        for (uint32_t i = 0; i < 4u && at + i < length; i++) {
            out[at + i] = (uint8_t)(word >> (8u * i));
        }
    }
    return FCPID_BOARD_OK;
}
