"""Shared helpers of the service tests (not a test module)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mapper.client import MapperClient, MapperRpcError


def wall_cloud(x: float = 3.0, half: float = 1.0, step: float = 0.05) -> np.ndarray:
    """A square wall at body x = ``x`` (m), facing the vehicle."""
    ys, zs = np.meshgrid(np.arange(-half, half, step), np.arange(-half, half, step))
    return np.column_stack([np.full(ys.size, x), ys.ravel(), zs.ravel()])


def pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


#: grpc.Channel method name per (client_streaming, server_streaming) of an RPC.
RPC_KIND = {
    (False, False): "unary_unary",
    (False, True): "unary_stream",
    (True, False): "stream_unary",
    (True, True): "stream_stream",
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_subprocess(args: list[str], port: int, cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mapper.cli", "serve", "--address", f"127.0.0.1:{port}", *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    return proc


def wait_serving(port: int, proc: subprocess.Popen, timeout: float = 120.0) -> MapperClient:
    c = MapperClient(f"127.0.0.1:{port}", timeout=10)
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            raise AssertionError(f"server exited: {proc.stdout.read()}")
        try:
            if c.health() == "SERVING":
                return c
        except MapperRpcError:
            time.sleep(0.2)
    raise AssertionError("server did not start")


def imu_at(stamp: float = 0.0):
    """A level IMU sample (the pipeline's navigation needs one before the first frame)."""
    from mapper.measurements import ImuSample

    return ImuSample(stamp, np.zeros(3), np.array([0.0, 0.0, 9.81]), np.array([0.0, 0.0, 0.0, 1.0]))
