"""The serial wire protocol between the Jetson and the STM32 motor board (sans-I/O). Standard library only."""
