"""A live view for `skeljax stream --serve`: the raw and refined skeletons as `foxglove.SceneUpdate`
messages on a Foxglove WebSocket server (the `foxglove-sdk` package, extra `skeljax[live]`).

Open Foxglove, connect to `ws://HOST:PORT`, add a 3D panel and enable the topics
`/skeleton/raw/scene` (grey) and `/skeleton/scene` (refined, per body colour); frame `camera`.
"""

from __future__ import annotations

import numpy as np

from ._errors import SkeljaxError
from ._topology import Topology

_COLOURS = ((0.1, 0.6, 1.0), (1.0, 0.5, 0.1), (0.2, 0.8, 0.3), (0.9, 0.2, 0.6))


class LiveView:
    """Publishes skeletons to Foxglove as they are pushed (`raw`) and refined (`refined`)."""

    def __init__(self, topology: Topology, address: str = "127.0.0.1:8765"):
        try:
            import foxglove
            from foxglove import channels, messages
        except ImportError:
            raise SkeljaxError(
                "--serve needs the Foxglove SDK: pip install 'skeljax[live]' (the foxglove-sdk package)"
            ) from None
        host, _, port = address.rpartition(":")
        try:
            port_number = int(port)
        except ValueError:
            raise SkeljaxError(f"--serve: expected HOST:PORT, got {address!r}") from None
        self._m = messages
        self._bones = np.asarray(topology.bones, dtype=np.intp).reshape(-1, 2)
        self._server = foxglove.start_server(name="skeljax stream", host=host or "127.0.0.1", port=port_number)
        self._raw = channels.SceneUpdateChannel("/skeleton/raw/scene")
        self._refined = channels.SceneUpdateChannel("/skeleton/scene")
        self.port = int(self._server.port)
        print(f"serving on ws://{host or '127.0.0.1'}:{self.port} (Foxglove: open a WebSocket connection; "
              "3D panel topics /skeleton/raw/scene and /skeleton/scene)", flush=True)

    def _entity(self, body, t: float, positions: np.ndarray, colour, width: float):
        m = self._m
        ok = np.isfinite(positions[self._bones]).all(axis=(-1, -2))
        points = [m.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in positions[self._bones[ok]].reshape(-1, 3)]
        r, g, b = colour
        line = m.LinePrimitive(type=m.LinePrimitiveLineType.LineList, thickness=width, scale_invariant=True,
                               points=points, color=m.Color(r=r, g=g, b=b, a=1.0))
        return m.SceneEntity(timestamp=m.Timestamp.from_epoch_secs(t), frame_id="camera", id=f"body {body}", lines=[line])

    def raw(self, body, t: float, positions: np.ndarray) -> None:
        """Publish an input frame (grey)."""
        self._raw.log(self._m.SceneUpdate(entities=[self._entity(body, t, np.asarray(positions), (0.6, 0.6, 0.6), 2.0)]))

    def refined(self, body, frame) -> None:
        """Publish a refined `StreamFrame`."""
        colour = _COLOURS[hash(body) % len(_COLOURS)]
        self._refined.log(self._m.SceneUpdate(entities=[self._entity(body, frame.timestamp, frame.positions, colour, 4.0)]))

    def close(self) -> None:
        self._server.stop()
