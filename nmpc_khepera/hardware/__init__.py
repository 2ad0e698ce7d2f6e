"""The Khepera for real: the K-Team serial protocol, two-rate commands (and, next, the driver and emulator)."""
