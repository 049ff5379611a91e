"""Serial link to the STM32 motor board (imperative shell)."""
