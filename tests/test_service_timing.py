"""Replica bookkeeping and the diagnosis stage log of the server.

The replica keeps voxel states and per-block occupied/free counts incrementally (the worker
sends the states of the changed blocks); the published stats must equal what the map
computes from scratch. With ``timing_log`` set, the server writes one record per
QueryDistance call (joined to the client's send time) and the writer's publishes.
"""

from __future__ import annotations

import json
import time

import grpc
import numpy as np
import pytest
from service_helpers import pose, wall_cloud

from mapper.client import MapperClient
from mapper.rig import default_rig
from mapper.service.proto_gen import mapper_pb2 as pb
from mapper.service.server import MapperServer, ServerConfig
from mapper.service.timing import CLIENT_SEND_KEY
from mapper.voxel.config import FREE, OCCUPIED


def _from_scratch(view) -> dict:
    """Occupied/free voxel counts of a view recomputed from its counts, not its caches."""
    from mapper.voxel.queries import states_of

    store = view.map._store
    buf, _ = store.active()
    st = states_of(store.counts_view()[buf].transpose(0, 2, 1), view.map.config)
    return {"occupied": int((st == OCCUPIED).sum()), "free": int((st == FREE).sum())}


@pytest.mark.parametrize("ingest_process", [False, True])
def test_replica_stats_match_the_map(tmp_path, ingest_process):
    cfg = ServerConfig(
        address="127.0.0.1:0",
        map_dir=tmp_path,
        snapshot_interval=60.0,
        grace=1.0,
        ingest_process=ingest_process,
        publish_interval=0.0,
    )
    srv = MapperServer(default_rig(), cfg)
    srv.start()
    try:
        with MapperClient(srv.address, timeout=60.0) as c:
            c.wait_ready(60)
            seen = []
            for i, y in enumerate((0.0, 0.6, -0.6, 1.2)):
                c.integrate_cloud(0.1 * (i + 1), wall_cloud(), pose(0.0, y, 0.0))
                view = srv.store.view
                ref = _from_scratch(view)
                assert view.stats["occupied"] == ref["occupied"] > 0
                assert view.stats["voxels"] == ref["occupied"] + ref["free"]
                seen.append(view.stats["occupied"])
            # clearing turns occupied voxels unknown: the changed blocks' counts follow
            c.clear_box([2.0, -3.0, -3.0], [4.0, 0.0, 3.0])
            view = srv.store.view
            ref = _from_scratch(view)
            assert view.stats["occupied"] == ref["occupied"] < seen[-1]
            assert view.stats["voxels"] == ref["occupied"] + ref["free"]
            # and the query path sees the same map as the stats
            assert c.stats()["occupied_voxels"] == ref["occupied"]
    finally:
        srv.stop(grace=0.5, save=False)


def test_timing_log_records_calls_and_publishes(tmp_path):
    log = tmp_path / "timing.json"
    cfg = ServerConfig(
        address="127.0.0.1:0",
        map_dir=tmp_path,
        snapshot_interval=60.0,
        grace=1.0,
        timing_log=log,
    )
    srv = MapperServer(default_rig(), cfg)
    srv.start()
    try:
        with MapperClient(srv.address, timeout=30.0) as c:
            c.wait_ready()
            c.integrate_cloud(0.1, wall_cloud(), pose())
            sent = []
            for x in (0.0, 1.0, 2.0):
                t0 = time.monotonic()
                req = pb.DistanceRequest(points=pb.Points(xyz=[x, 0.0, 0.0]), max_distance=2.0)
                r = c.stub.QueryDistance(req, timeout=10, metadata=((CLIENT_SEND_KEY, repr(t0)),))
                assert len(r.distance) == 1
                sent.append(t0)
            c.distance(np.zeros((1, 3)))  # without the metadata: recorded with NaN
            with pytest.raises(grpc.RpcError):  # a refused call is not recorded
                c.stub.QueryDistance(
                    pb.DistanceRequest(points=pb.Points(xyz=[1.0, 2.0])), timeout=10
                )
    finally:
        srv.stop(grace=0.5, save=False)
    data = json.loads(log.read_text())
    calls = data["calls"]
    assert len(calls) == 4
    by_send = {c[0]: c for c in calls if c[0] == c[0]}
    assert sorted(by_send) == sorted(sent)
    assert sum(1 for c in calls if c[0] != c[0]) == 1
    for c in calls:
        stamps = c[1:]
        assert stamps == sorted(stamps)  # enter <= decoded <= pinned <= queried <= built
    for t0 in sent:
        assert by_send[t0][1] >= t0  # the handler starts after the client sent
    names = {e[0] for e in data["events"]}
    assert {"job", "publish", "pub.changes", "pub.apply"} <= names
    assert all(e[2] >= e[1] for e in data["events"])
