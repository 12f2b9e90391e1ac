"""A client in a second language meets the contract from ``mapper.proto`` alone.

``tests/node/contract_client.mjs`` (Node.js, ``@grpc/grpc-js`` + ``@grpc/proto-loader``,
pinned in ``tests/node/package-lock.json``) runs against ``mapper serve`` on a loopback port
with a token: health without the token, both reflection versions, the rig, ingest (IMU
first), every query RPC, export, map updates, the planner streams, errors and the token.
It prints a JSON summary; the answers must equal the Python client's bit for bit.

The npm packages are installed once into ``tests/node/node_modules`` (git-ignored) and
reused while ``package-lock.json`` is unchanged.
"""

from __future__ import annotations

import base64
import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from service_helpers import free_port, serve_subprocess, wait_serving

from mapper.client import MapperClient
from mapper.rig import default_rig

NODE_DIR = Path(__file__).parent / "node"
TOKEN = "node-contract-token"
MAX_POINTS = 5000
_STAMP = ".installed-lock-sha256"


@pytest.fixture(scope="session")
def node() -> str:
    """The ``node`` binary with the client's npm packages installed (``npm ci``)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip(
            "node/npm not found on PATH: the Node.js contract client needs Node.js >= 18 "
            "and npm (e.g. apt-get install nodejs npm)"
        )
    lock = NODE_DIR / "package-lock.json"
    digest = hashlib.sha256(lock.read_bytes()).hexdigest()
    stamp = NODE_DIR / "node_modules" / _STAMP
    if not stamp.exists() or stamp.read_text().strip() != digest:
        r = subprocess.run(
            [npm, "ci", "--no-audit", "--no-fund", "--loglevel=error"],
            cwd=NODE_DIR,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 0, f"npm ci in {NODE_DIR} failed:\n{r.stdout}\n{r.stderr}"
        stamp.write_text(digest)
    return node


@pytest.fixture(scope="module")
def run(node, tmp_path_factory):
    """``mapper serve --token`` on a free port, the Node client's summary, and a Python
    client of the same server (after the Node client finished)."""
    d = tmp_path_factory.mktemp("node-contract")
    port = free_port()
    proc = serve_subprocess(
        ["--map-dir", str(d / "maps"), "--token", TOKEN, "--max-points", str(MAX_POINTS)]
        # the pipeline in the serving process: one interpreter to start, not two
        + ["--snapshot-interval", "60", "--grace", "1", "--no-ingest-process"],
        port,
        d,
    )
    try:
        wait_serving(port, proc, timeout=120).close()
        r = subprocess.run(
            [node, str(NODE_DIR / "contract_client.mjs"), "--address", f"127.0.0.1:{port}"]
            + ["--token", TOKEN, "--max-points", str(MAX_POINTS)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0, f"node client failed:\n{r.stderr}"
        summary = json.loads(r.stdout)
        with MapperClient(f"127.0.0.1:{port}", token=TOKEN, timeout=30) as c:
            yield summary, c
    finally:
        proc.terminate()
        proc.communicate(timeout=60)


def _nan(values) -> np.ndarray:
    """JSON carries NaN as null."""
    return np.array([np.nan if v is None else v for v in values], np.float64)


def test_health_open_and_token_required_elsewhere(run):
    s, _ = run
    assert s["health"] == {"server": "SERVING", "mapper.v1.MapperService": "SERVING"}
    assert s["auth"] == {
        "missing": "UNAUTHENTICATED",
        "wrong": "UNAUTHENTICATED",
        "malformed": "UNAUTHENTICATED",
        "reflection_missing": "UNAUTHENTICATED",
    }


@pytest.mark.parametrize("version", ["v1", "v1alpha"])
def test_reflection_both_versions(run, version):
    s, _ = run
    r = s["reflection"][version]
    assert r["code"] == "OK"
    contract = {"name": "mapper/v1/mapper.proto", "package": "mapper.v1"}
    for key in ("by_name", "by_symbol", "by_message_symbol"):
        (f,) = r[key]
        assert {k: f[k] for k in contract} == contract and f["services"] == ["MapperService"]
        assert {"Rig", "RaycastResponse", "IngestAck"} <= set(f["messages"])
    assert {
        "mapper.v1.MapperService",
        "grpc.health.v1.Health",
        "grpc.reflection.v1.ServerReflection",
        "grpc.reflection.v1alpha.ServerReflection",
    } <= set(r["services"])
    assert r["old_name"] == [{"error": 5}]  # NOT_FOUND


def test_rig_equals_python(run):
    s, c = run
    rig = c.rig()
    assert s["rig"]["name"] == rig["name"] == default_rig().name
    for key in ("horizontal", "vertical", "pressure"):
        assert s["rig"][f"{key}_mount"] == rig[key]["mount"], key
    assert s["rig"]["water_density"] == rig["pressure"]["water_density"]


def test_ingest_statuses_per_payload(run):
    s, _ = run
    assert s["ingest"]["code"] == "OK"
    acks = s["ingest"]["acks"]
    assert [a["seq"] for a in acks] == list(range(10))
    assert [a["status"].removeprefix("INGEST_STATUS_") for a in acks] == [
        "SKIPPED",  # a pair before the first IMU sample
        "ACCEPTED",
        "ACCEPTED",  # depth with pressure 0 (unknown): its depth is used
        "INTEGRATED",
        "ACCEPTED",
        "INTEGRATED",
        "DROPPED",  # the same IMU stamp twice
        "INTEGRATED",
        "INTEGRATED",
        "REJECTED",
    ]
    assert "no attitude yet" in acks[0]["error"] and "IMU" in acks[0]["error"]
    assert "not after the previous" in acks[6]["error"]
    assert "points_body.xyz" in acks[9]["error"]
    assert [a["frame_id"] for a in acks if a["status"].endswith("INTEGRATED")] == [0, 1, 2, 3]
    assert acks[7]["n_points"] == 400
    assert s["integrate_cloud"] == {"status": "INGEST_STATUS_INTEGRATED"}


def test_query_answers_equal_python(run):
    s, c = run
    q = s["queries"]
    pts = np.asarray(q["points"], np.float64)
    states, prob = c.occupancy(pts)
    assert q["occupancy"]["states"] == states.tolist()
    assert np.array_equal(np.asarray(q["occupancy"]["probability"], np.float32), prob)
    assert 1 in states.tolist() and -1 in states.tolist()

    dist, grad, nearest = c.distance(pts, max_distance=q["distance"]["max_distance"])
    np.testing.assert_array_equal(_nan(q["distance"]["distance"]), dist)
    np.testing.assert_array_equal(_nan(q["distance"]["gradient"]), grad.ravel())
    np.testing.assert_array_equal(_nan(q["distance"]["nearest"]), nearest.ravel())

    r = q["raycast"]
    hit, entry, rdist, voxels = c.raycast_voxels(r["origins"], r["directions"], r["max_range"])
    assert r["hit"] == hit.astype(int).tolist() == [1, 1, 0]
    np.testing.assert_array_equal(_nan(r["points"]), entry.ravel())
    np.testing.assert_array_equal(_nan(r["distance"]), rdist)
    assert r["voxel_index"] == voxels.ravel().tolist()
    assert r["resolution"] == c.stats()["resolution"]

    g = q["grid"]
    grid, origin, res = c.grid(g["box_min"], g["box_max"])
    assert g["shape"] == list(grid.shape) and g["origin"] == origin.tolist()
    assert base64.b64decode(g["states_b64"]) == grid.tobytes() and g["resolution"] == res

    assert q["stats"]["replay_state"] == "REPLAY_STATE_NONE"
    assert q["stats"]["frames_integrated"] == c.stats()["frames_integrated"] == 5


def test_export_watch_and_planner_streams(run):
    s, c = run
    e = s["export"]
    assert e["code"] == "OK" and e["sha256_ok"] and e["header"] == "ply"
    assert e["bytes"] == e["total_size"] > 0 and e["chunks"] == -(-e["bytes"] // 1024)

    w = s["watch"]
    assert w["n_centers"] == w["n_states"] > 0 and w["occupied"] > 0

    sd = s["stream_distance"]
    assert sd["code"] == "OK" and sd["responses"] == 200 and sd["in_order"]
    dist, _, _ = c.distance([[2.0, 0.0, 0.0]], max_distance=2.0)
    assert sd["first"] == dist.tolist()

    so = s["stream_occupancy"]
    # the bad second request ends the stream after the first answer, naming the field
    assert so["code"] == "INVALID_ARGUMENT" and "points.xyz" in so["details"]
    assert so["responses"] == 1
    assert so["first"] == c.occupancy(s["queries"]["points"])[0].tolist()


def test_errors_have_documented_codes(run):
    s, _ = run
    expected = {
        "nan_point": ("INVALID_ARGUMENT", "points.xyz"),
        "bad_length": ("INVALID_ARGUMENT", "points.xyz"),
        "too_many_points": ("RESOURCE_EXHAUSTED", "points.xyz"),
        "max_distance": ("RESOURCE_EXHAUSTED", "max_distance"),
        "ray_range": ("RESOURCE_EXHAUSTED", "max_range"),
        "bad_name": ("INVALID_ARGUMENT", "name"),
        "missing_map": ("NOT_FOUND", "name"),
        "bad_format": ("INVALID_ARGUMENT", "format"),
    }
    for key, (code, field) in expected.items():
        got = s["errors"][key]
        assert got["code"] == code and field in got["details"], (key, got)
    assert s["save_load"]["load_version"] > s["save_load"]["save_version"] > 0
