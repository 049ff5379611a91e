"""Pure functional core: fleet model, formation maths, controllers, estimator.

No I/O, no asyncio, no clocks."""
