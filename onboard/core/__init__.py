"""The core: fleet model, formation maths, follower laws and their registry, leader, estimator, state machine.

No asyncio, no clocks (time is a parameter), no global mutable state (the law registry of :mod:`.laws` is
filled once at import); no I/O but :mod:`.config`'s reading of fleet files. Values are frozen dataclasses
and most functions are pure. The stateful objects (the controllers of :mod:`.robot`, the reference shaper,
the estimator's calibrator and estimator, the neighbour cache, the state machine) hold only their own
state, which only their methods change."""
