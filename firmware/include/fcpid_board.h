/* fcpid_board.h: the drive firmware's one MCU-specific interface. Everything above it (the
 * bootloader, the services, the controller) is portable C99; a board implements these for
 * its part. Two boards implement it: firmware/boards/ (the STM32G4 the emulated board models
 * register by register) and the host test board.
 *
 * The drive's flash region (FCPID_FLASH_SIZE bytes, fcpid_flash_layout.h) is read through a
 * pointer, as memory-mapped flash is, and changed only through erase and program, with NOR
 * semantics: erase sets a sector to 0xFF, programming can only clear bits. Seeds come from
 * the board's random source. */
#ifndef FCPID_BOARD_H
#define FCPID_BOARD_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FCPID_BOARD_OK 0
#define FCPID_BOARD_FLASH_ERROR (-1) /* the flash controller reported a failure */

/* The drive's flash region, FCPID_FLASH_SIZE bytes, readable in place. */
const uint8_t *fcpid_board_flash(void);

/* Erase one FCPID_FLASH_SECTOR_SIZE sector of the region (sector 0 at its start). */
int32_t fcpid_board_flash_erase(uint32_t sector);

/* Program length bytes at offset (a multiple of FCPID_FLASH_WRITE_UNIT) of the region; the
 * last unit is padded with 0xFF. The range must lie inside the region. */
int32_t fcpid_board_flash_program(uint32_t offset, const uint8_t *data, uint32_t length);

/* length bytes from the board's true random source (security-access seeds). Returns
 * FCPID_BOARD_OK, or FCPID_BOARD_RANDOM_ERROR when the source failed: then out[] must not be
 * used (a seed must never be predictable). */
#define FCPID_BOARD_RANDOM_ERROR (-3)
int32_t fcpid_board_random(uint8_t *out, uint32_t length);

#ifdef __cplusplus
}
#endif

#endif /* FCPID_BOARD_H */
