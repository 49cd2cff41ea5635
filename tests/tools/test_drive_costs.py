"""tools/drive_costs.py measures the drive build's boot chain on the emulated board."""

from __future__ import annotations

from tools.drive_costs import costs, table


def test_the_boot_chain_costs_are_measured_and_fit_the_part() -> None:
    figures = costs()
    operations = figures["operations"]
    assert set(operations) == {"trial boot", "SHA-256 of a 16 KiB slot",
                               "HMAC-SHA256 of a 16-byte seed", "Ed25519 verification"}
    # a 16 KiB hash costs more than the boot, which hashes only the stored image
    assert 0 < operations["trial boot"]["instructions"] < \
        operations["SHA-256 of a 16 KiB slot"]["instructions"]
    assert operations["Ed25519 verification"]["stack_bytes"] < 8192
    assert 0 < figures["sizes"]["flash"] < 468 * 1024
    assert "Ed25519 verification" in table(figures)
