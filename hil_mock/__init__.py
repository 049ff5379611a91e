"""Stand-ins for the hardware and the network: virtual plant, sensors, mock STM32, simulator, fleet runner."""
