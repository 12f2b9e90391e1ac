"""The view's channels and its two sinks: the Foxglove WebSocket server and an MCAP file.

Each view has its own ``foxglove.Context``, so two views in one process (tests) do not
share channels. Topics (frames in :mod:`mapper.view.messages`):

=============================== ================== ==========================================
topic                           schema             content
=============================== ================== ==========================================
``/map/voxels``                 VoxelGrid          the occupancy map (``state``: 1 occupied,
                                                   0 free, 0.5 unknown)
``/map/occupied``               PointCloud         occupied voxel centres (for viewers
                                                   without VoxelGrid)
``/cloud``                      PointCloud         the frame's fused cloud (body frame)
``/tf``                         FrameTransforms    map -> body -> each sonar
``/trajectory/estimated``       PosesInFrame       the pose graph's track
``/trajectory/dead_reckoning``  PosesInFrame       dead reckoning
``/trajectory/truth``           PosesInFrame       the simulator's truth (when the log has it)
``/graph``                      SceneUpdate        keyframes and accepted loop closures
``/sonar/{h,v}/polar``          RawImage           the polar image
``/sonar/{h,v}/fan``            RawImage           the Cartesian fan
``/sonar/{h,v}/*/detections``   ImageAnnotations   CFAR detections on either image
``/sonar/{h,v}/fan3d``          PointCloud         the fan in the sonar's frame
=============================== ================== ==========================================
"""

from __future__ import annotations

import errno
import socket
from pathlib import Path

from mapper.view.errors import ViewError

WHICH = {"horizontal": "h", "vertical": "v"}


def topics() -> dict[str, str]:
    """topic -> foxglove schema name, every channel a view opens."""
    out = {
        "/map/voxels": "foxglove.VoxelGrid",
        "/map/occupied": "foxglove.PointCloud",
        "/cloud": "foxglove.PointCloud",
        "/tf": "foxglove.FrameTransforms",
        "/trajectory/estimated": "foxglove.PosesInFrame",
        "/trajectory/dead_reckoning": "foxglove.PosesInFrame",
        "/trajectory/truth": "foxglove.PosesInFrame",
        "/graph": "foxglove.SceneUpdate",
    }
    for w in WHICH.values():
        out[f"/sonar/{w}/polar"] = "foxglove.RawImage"
        out[f"/sonar/{w}/fan"] = "foxglove.RawImage"
        out[f"/sonar/{w}/polar/detections"] = "foxglove.ImageAnnotations"
        out[f"/sonar/{w}/fan/detections"] = "foxglove.ImageAnnotations"
        out[f"/sonar/{w}/fan3d"] = "foxglove.PointCloud"
    return out


class ViewSinks:
    """A foxglove Context with every channel of :func:`topics`, a WebSocket server on
    ``address`` (host, port) and/or an MCAP writer on ``mcap``."""

    def __init__(
        self,
        address: tuple[str, int] | None = None,
        mcap: str | Path | None = None,
        name: str = "mapper",
    ) -> None:
        import foxglove
        from foxglove import channels as ch

        kinds = {
            "foxglove.VoxelGrid": ch.VoxelGridChannel,
            "foxglove.PointCloud": ch.PointCloudChannel,
            "foxglove.FrameTransforms": ch.FrameTransformsChannel,
            "foxglove.PosesInFrame": ch.PosesInFrameChannel,
            "foxglove.SceneUpdate": ch.SceneUpdateChannel,
            "foxglove.RawImage": ch.RawImageChannel,
            "foxglove.ImageAnnotations": ch.ImageAnnotationsChannel,
        }
        self.context = foxglove.Context()
        self.channels = {t: kinds[s](t, context=self.context) for t, s in topics().items()}
        self.server = None
        self.server_host = address[0] if address is not None else None
        self.mcap = None
        self.mcap_path = Path(mcap) if mcap is not None else None
        try:
            if mcap is not None:
                self.mcap = _open_mcap(Path(mcap), self.context)
            if address is not None:
                self.server = _start_server(address, self.context, name)
        except BaseException:
            self.close()
            raise

    @property
    def port(self) -> int | None:
        return None if self.server is None else int(self.server.port)

    def log(self, topic: str, message, log_time_ns: int) -> None:
        self.channels[topic].log(message, log_time=log_time_ns)

    def close(self) -> None:
        """Finish the MCAP file (its summary and indexes) and stop the server."""
        if self.mcap is not None:
            self.mcap.close()
            self.mcap = None
        if self.server is not None:
            self.server.stop()
            self.server = None


def _port_free(host: str, port: int) -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                return False
            raise ViewError(f"--view: cannot listen on {host}:{port} ({e.strerror})") from None
    return True


def _start_server(address: tuple[str, int], context, name: str):
    import foxglove

    host, port = address
    # The SDK would report a port in use only in its log; ask first, to name the fix.
    if port and not _port_free(host, port):
        raise ViewError(
            f"--view: port {port} on {host} is in use (another view or program); pick another, "
            "e.g. --view 8766, or --view 0 for any free port"
        )
    try:
        return foxglove.start_server(name=name, host=host, port=port, context=context)
    except Exception as e:  # the SDK raises its own error types
        raise ViewError(f"--view: cannot listen on {host}:{port} ({e})") from None


def _open_mcap(path: Path, context):
    import foxglove

    if path.is_dir():
        raise ViewError(f"--mcap: {path} is a folder; give a file name, e.g. {path / 'view.mcap'}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ViewError(f"--mcap: folder {parent} does not exist; create it or pick another path")
    try:
        return foxglove.open_mcap(path, allow_overwrite=True, context=context)
    except Exception as e:
        raise ViewError(f"--mcap: cannot write {path} ({e}); pick a writable path") from None
