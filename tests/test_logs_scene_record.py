"""A dive log's scene record is input like any other: a bad one is one line naming the field.

Each test writes a log with the project's writer (or, for text the writer would not
produce, a raw bag), with a valid scene record but for one field, and runs ``mapper
inspect --check`` and ``mapper reconstruct`` as a user would.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from test_logs import oculus_ping_msg, ping, raw_bag, small_rig

from mapper.cli import main
from mapper.logs import DiveLogWriter, schema
from mapper.measurements import ImuSample
from mapper.sim.scene_record import check_scene_record
from mapper.sim.scenes import make_scene
from mapper.sonar import SonarPair

RIG = small_rig()


def valid_record() -> dict:
    d = make_scene("piling").to_dict()
    d["rig"] = {
        "name": "BlueROV2",
        "preset": None,
        "pitch_deg": 10.0,
        "T_body_horizontal": np.eye(4).tolist(),
        "T_body_vertical": np.eye(4).tolist(),
    }
    d["display"] = {"gain_db": 0.0, "gamma": 1.0}
    d["dive"] = {"duration_s": 1.0}
    return d


def write_log(path, record: dict) -> None:
    rng = np.random.default_rng(1)
    with DiveLogWriter(path, RIG) as w:
        w.write_pair(SonarPair(ping(RIG.horizontal, 0.0, rng), ping(RIG.vertical, 0.0, rng)))
        w.write_imu(ImuSample(0.0, np.zeros(3), np.array([0, 0, 9.8])))
        w.write_scene(record)


def one_line(capsys, *argv) -> str:
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("mapper: error:"), err
    return err


def _set(path: tuple, value):
    def corrupt(d):
        target = d
        for k in path[:-1]:
            target = target[k]
        target[path[-1]] = value
        return d

    return corrupt


CORRUPTIONS = {
    "rig not an object": (_set(("rig",), "abc"), "rig: expected a JSON object"),
    "text pitch": (_set(("rig", "pitch_deg"), "ten"), "rig.pitch_deg"),
    "pitch out of range": (_set(("rig", "pitch_deg"), 400.0), "rig.pitch_deg"),
    "rig matrix of text": (_set(("rig", "T_body_vertical"), [["a"] * 4] * 4), "T_body_vertical"),
    "radius as text": (_set(("primitives", 0, "radius"), "thick"), "primitives[0].radius"),
    "centre too short": (_set(("primitives", 0, "center_xy"), [1.0]), "primitives[0].center_xy"),
    "unknown primitive kind": (_set(("primitives", 0, "kind"), "torus"), "primitives[0].kind"),
    "unknown record key": (_set(("kind",), "wreck"), "scene.kind"),
    "display as list": (_set(("display",), [1, 2]), "display"),
    "reflectivity text": (_set(("reflectivity", 0), "shiny"), "reflectivity[0]"),
}


@pytest.mark.parametrize("case", sorted(CORRUPTIONS))
def test_bad_scene_record_field_is_named(tmp_path, capsys, case):
    corrupt, field = CORRUPTIONS[case]
    path = tmp_path / "scene.bag"
    write_log(path, corrupt(copy.deepcopy(valid_record())))
    for argv in (("inspect", path, "--check"), ("reconstruct", path, "--out", tmp_path / "o")):
        err = one_line(capsys, *argv)
        assert str(path) in err and RIG.ground_truth.scene_topic in err and field in err, err
    assert not (tmp_path / "o").exists()


def test_valid_record_passes(tmp_path, capsys):
    assert check_scene_record(valid_record())["name"] == "piling"
    path = tmp_path / "scene.bag"
    write_log(path, valid_record())
    assert main(["inspect", str(path), "--check"]) == 0
    assert "scene: piling" in capsys.readouterr().out


@pytest.mark.parametrize(
    "text", ["[" * 100_000 + "]" * 100_000, '{"a": "' + "x" * (5 << 20) + '"}']
)
def test_deep_or_huge_scene_text_is_refused_before_parsing(tmp_path, capsys, text):
    ts = schema.typestore()
    img = np.zeros((50, 64), np.uint8)
    path = tmp_path / "deep.bag"
    raw_bag(
        path,
        [
            (RIG.horizontal.topic, schema.OCULUS_PING, 0, oculus_ping_msg(img, 0.0)),
            (RIG.vertical.topic, schema.OCULUS_PING, 0, oculus_ping_msg(img, 0.0)),
            (RIG.ground_truth.scene_topic, schema.STRING, 0, ts.types[schema.STRING](data=text)),
        ],
    )
    err = one_line(capsys, "inspect", path, "--check")
    assert RIG.ground_truth.scene_topic in err and ("nests" in err or "bytes" in err), err
