"""The ground station's live view of the fleet (``onboard-ctl foxglove``, ``hil-mock fleet --foxglove``;
docs/live-view.md). :mod:`onboard.ground.live` builds what is shown (pure), :mod:`onboard.ground.layout` the
Foxglove layout, :mod:`onboard.ground.foxglove` serves it (Zenoh in, Foxglove WebSocket out). Nothing of the
robot's daemon imports this package, and ``foxglove`` (the ``ground`` extra) is imported only here."""
