"""``mapper merge`` and ``mapper simulate --campaign``: dives of one site placed by their
fixes, registered to each other, joined in the site graph and integrated again.

One module fixture simulates three short pier dives that overlap (each starts 10 deg further
round the loop) and reconstructs them; the tests share it.
"""

from __future__ import annotations

import json
import math
import shutil
import weakref
from pathlib import Path

import numpy as np
import pytest

from mapper.campaign import CampaignError
from mapper.campaign.dives import find_dives
from mapper.campaign.merge import SITE_MAP_FILE, merge_dives
from mapper.campaign.site_graph import GraphConfig, solve_site
from mapper.campaign.site_prior import DIVE_PRIOR_FILE, SitePrior, sidecar_path
from mapper.campaign.site_registration import DiveMatch, MatchConfig, correlative_search
from mapper.cli import main
from mapper.eval.site import site_alignment
from mapper.eval.trajectory import poses_at, read_tum
from mapper.sim.campaign import CAMPAIGN_FILE, CampaignDive, plan_campaign, write_campaign
from mapper.sim.dive import DiveSpec, SimError
from mapper.transforms import rpy_to_matrix

DIVE_S = 24.0
FIX_SIGMA = (0.5, 1.5)  # m, deg


def _truth(log: Path):
    from mapper.eval.trajectory import poses_from_samples
    from mapper.logs import DiveLog

    with DiveLog.open(log) as lg:
        return poses_from_samples(lg.ground_truth())


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """Three overlapping 24 s pier dives, their logs and fixes, and each one reconstructed
    into its own folder (with its fix copied in as site_prior.json for the first two)."""
    from mapper.reconstruct import reconstruct

    root = tmp_path_factory.mktemp("campaign")
    rng = np.random.default_rng(5)
    plan = []
    for k in range(3):
        spec = DiveSpec("pier", "pier", DIVE_S, "field", 0.0, seed=40 + k, start_deg=180 + 10 * k,
                        direction=1, standoff_m=8.5 + 0.2 * k)  # fmt: skip
        err = rng.normal(0.0, [FIX_SIGMA[0], FIX_SIGMA[0], FIX_SIGMA[1]])
        plan.append(CampaignDive(f"dive_{k:02d}", spec, tuple(float(e) for e in err)))
    logs = root / "logs"
    record = write_campaign(plan, logs, *FIX_SIGMA, workers=2)
    folders = []
    for k, d in enumerate(plan):
        out = root / "dives" / d.name
        reconstruct(logs / f"{d.name}.bag", out, progress=False, write_frame_clouds=False)
        if k < 2:
            shutil.copy(sidecar_path(logs / f"{d.name}.bag"), out / DIVE_PRIOR_FILE)
        folders.append(out)
    # The third dive's fix is found beside its log through a campaign manifest.
    batch = root / "batch"
    batch.mkdir()
    shutil.move(str(folders[2]), batch / plan[2].name)
    folders[2] = batch / plan[2].name
    (batch / "manifest.json").write_text(
        json.dumps(
            {
                "format": 1,
                "dives": {
                    plan[2].name: {"log": str(logs / f"{plan[2].name}.bag"), "status": "done"},
                    "dive_failed": {"log": str(logs / "x.bag"), "status": "failed"},
                },
            }
        )
    )
    return root, plan, record, folders, batch


@pytest.fixture(scope="module")
def merged(campaign, tmp_path_factory):
    root, plan, record, folders, batch = campaign
    out = tmp_path_factory.mktemp("site")
    return merge_dives([folders[0], folders[1], batch], out, progress=False, force=True)


def test_the_campaign_log_records_each_dives_true_start_and_fix(campaign):
    root, plan, record, folders, _ = campaign
    assert [d["name"] for d in record["dives"]] == [d.name for d in plan]
    for d in record["dives"]:
        log = root / "logs" / d["log"]
        stamps, poses = _truth(log)
        T0 = poses_at(np.array([0.0]), stamps, poses)[0]
        true = d["true_start"]
        assert np.allclose([true["x_m"], true["y_m"], true["z_m"]], T0[:3, 3], atol=1e-6)
        assert math.isclose(
            true["yaw_deg"], math.degrees(math.atan2(T0[1, 0], T0[0, 0])), abs_tol=1e-6
        )
        fix = SitePrior.load(sidecar_path(log))
        assert math.isclose(fix.x_m - d["fix_error"]["x_m"], true["x_m"], abs_tol=1e-9)
        assert math.isclose(fix.yaw_deg - d["fix_error"]["yaw_deg"], true["yaw_deg"], abs_tol=1e-9)
        assert (fix.sigma_xy_m, fix.sigma_yaw_deg, fix.stamp) == (*FIX_SIGMA, 0.0)
    assert json.loads((root / "logs" / CAMPAIGN_FILE).read_text()) == record


def test_plan_campaign_spreads_dives_round_the_site():
    plan = plan_campaign(6, "mooring", duration_s=200.0, seed=3)
    assert len({d.spec.seed for d in plan}) == 6
    assert [d.spec.direction for d in plan] == [1, -1] * 3
    starts = np.array([d.spec.start_deg for d in plan])
    assert np.all(np.diff(starts) > 30)  # 60 deg apart, +-10 jitter
    assert all(100.0 <= d.spec.duration_s <= 200.0 for d in plan)
    assert plan == plan_campaign(6, "mooring", duration_s=200.0, seed=3)
    with pytest.raises(SimError, match="--campaign"):
        plan_campaign(0)
    with pytest.raises(SimError, match="loop site"):
        plan_campaign(2, "piling")
    with pytest.raises(SimError, match="only loop dives"):
        DiveSpec("piling", "orbit", 10.0, "tank", 20.0, start_deg=10.0)
    with pytest.raises(SimError, match="direction"):
        DiveSpec("pier", "pier", 10.0, "field", 0.0, direction=2)


def test_merge_aligns_the_dives_better_than_their_fixes(campaign, merged):
    root, plan, _, _, _ = campaign
    truths = [_truth(root / "logs" / f"{d.name}.bag") for d in plan]
    assert merged.dives == [d.name for d in plan]
    site = [read_tum(merged.out_dir / "trajectories" / f"{n}.tum") for n in merged.dives]
    _, after = site_alignment(merged.dives, site, truths)
    # The same trajectories placed by their fixes alone, gauged the same way.
    dives, _ = find_dives([*campaign[3][:2], campaign[4]])
    fix_only = []
    for dv, fx in zip(dives, merged.fixes, strict=True):
        stamps, poses = dv.trajectory()
        fix_only.append((stamps, fx @ poses))
    _, before = site_alignment(merged.dives, fix_only, truths)
    assert max(a.rms_m for a in after) < 0.12, after
    assert max(a.heading_rms_deg for a in after) < 1.0, after
    assert np.mean([a.rms_m for a in after]) < 0.5 * np.mean([b.rms_m for b in before]), before
    assert all(p.accepted for p in merged.pairs), merged.pairs
    assert sum(m.accepted for m in merged.matches) >= 3


def test_the_site_map_is_every_frame_integrated_at_its_site_pose(campaign, merged):
    from mapper.voxel import OccupancyMap

    dives, _ = find_dives([*campaign[3][:2], campaign[4]])
    site = OccupancyMap.load(merged.out_dir / SITE_MAP_FILE)
    reference = None
    next_id = 0
    for dv, C in zip(dives, merged.corrections, strict=True):
        m = OccupancyMap.load(dv.map_path)
        reference = reference or OccupancyMap(m.config)
        frames = {}
        for k, fid in enumerate(m.frame_ids()):
            rec = m.frame(fid)
            frames[next_id] = (C[k] @ rec.T_map_body, rec.points_body, rec.fans)
            next_id += 1
        for fid, frame in frames.items():  # one by one, as a single dive would integrate them
            reference.integrate_frame(fid, *frame)
    a, b = site.export_changes(0), reference.export_changes(0)
    order_a, order_b = np.lexsort(a["keys"].T), np.lexsort(b["keys"].T)
    assert np.array_equal(a["keys"][order_a], b["keys"][order_b])
    assert np.array_equal(a["counts"][order_a], b["counts"][order_b])
    assert merged.frames == next_id and site.stats()["frames"] == 0
    assert (merged.out_dir / "mesh.ply").stat().st_size > 0
    assert (merged.out_dir / "site.png").stat().st_size > 0
    report = (merged.out_dir / "report.md").read_text()
    assert "dive_00 - dive_01" in report and "dive_failed: left out" in report
    summary = json.loads((merged.out_dir / "site.json").read_text())
    assert [d["name"] for d in summary["dives"]] == merged.dives
    assert summary["peak_rss_mb"] > 0


def test_a_wrong_match_is_dropped_and_changes_nothing(campaign, merged):
    from mapper.campaign.merge import MergeConfig, _registration_models
    from mapper.campaign.submaps import dive_submap

    dives, _ = find_dives([*campaign[3][:2], campaign[4]])
    noise, T_bs, _ = _registration_models()
    cfg = MergeConfig()
    subs = [dive_submap(d, noise, cfg.segment_s, cfg.submap_voxel_m, T_bs) for d in dives]
    good = [m for m in merged.matches if m.accepted]
    priors = [d.prior for d in dives]
    clean = solve_site(subs, priors, [_copy(m) for m in good], GraphConfig())
    # A confident match one piling spacing (2.5 m) off, as an aliased registration gives.
    wrong = _copy(good[0])
    wrong.T_a_b = wrong.T_a_b.copy()
    wrong.T_a_b[0, 3] += 2.5
    matches = [_copy(m) for m in good] + [wrong]
    dirty = solve_site(subs, priors, matches, GraphConfig())
    assert not wrong.accepted and "inconsistent" in wrong.why
    assert all(m.accepted for m in matches[:-1])
    for a, b in zip(clean, dirty, strict=True):
        assert np.abs(a[:, :3, 3] - b[:, :3, 3]).max() < 0.01


def _copy(m: DiveMatch) -> DiveMatch:
    return DiveMatch(m.i, m.a, m.j, m.b, m.T_a_b.copy(), m.information.copy(), m.fitness,
                     m.inlier_rmse_m, accepted=True)  # fmt: skip


def test_merge_holds_one_dives_frames_at_a_time(campaign, tmp_path, monkeypatch):
    from mapper.voxel import OccupancyMap

    live, peak = [0], [0]
    original = OccupancyMap.load.__func__

    def counting_load(cls, path):
        m = original(cls, path)
        if m.frame_ids():  # a dive's map (the site map has no frames)
            live[0] += 1
            peak[0] = max(peak[0], live[0])
            weakref.finalize(m, lambda: live.__setitem__(0, live[0] - 1))
        return m

    monkeypatch.setattr(OccupancyMap, "load", classmethod(counting_load))
    folders = campaign[3]
    merge_dives(folders[:2], tmp_path / "site", progress=False, processes=1)
    assert peak[0] == 1


def test_correlative_search_finds_the_shift_and_flags_a_repeating_site():
    rng = np.random.default_rng(0)

    def piling(x, y):
        a = rng.uniform(0, 2 * np.pi, 300)
        z = rng.uniform(-4.5, -1.0, 300)
        return np.stack([x + 0.18 * np.cos(a), y + 0.18 * np.sin(a), z], axis=1)

    floor = np.column_stack([rng.uniform(-6, 8, 3000), rng.uniform(-6, 8, 3000),
                             np.full(3000, -5.0) + rng.normal(0, 0.01, 3000)])  # fmt: skip
    L = np.vstack([piling(x, y) for x, y in ((0, 0), (2.5, 0), (5, 0), (0, 2.5), (0, 5))] + [floor])
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(0, 0, math.radians(3.0))
    T[:3, 3] = (0.9, -0.7, 0.1)
    source = (L - T[:3, 3]) @ T[:3, :3]  # L seen from a frame T away
    found, score, ambiguity = correlative_search(
        L, source, np.eye(4), (2.0, 2.0, 0.4), 6.0, MatchConfig()
    )
    assert np.abs(found[:3, 3] - T[:3, 3]).max() <= 0.2
    assert abs(math.degrees(math.atan2(found[1, 0], found[0, 0])) - 3.0) <= 1.0
    assert score > 0 and ambiguity < MatchConfig().max_ambiguity
    # A long row of identical pilings: a shift by one spacing (2.4 m, a whole number of
    # cells) fits almost as well (12 of its 13 pilings).
    row = np.vstack([piling(2.4 * k, 0.0) for k in range(-6, 7)])
    _, _, ambiguous = correlative_search(row, row - [0.4, 0.0, 0.0], np.eye(4), (3.0, 1.0, 0.2), 2.0,
                                         MatchConfig())  # fmt: skip
    assert ambiguous > MatchConfig().max_ambiguity


def test_site_fixes_and_dive_folders_are_checked(tmp_path, campaign):
    good = tmp_path / "fix.json"
    SitePrior(1.0, 2.0, 30.0, 1.0, 2.0).save(good)
    assert SitePrior.load(good) == SitePrior(1.0, 2.0, 30.0, 1.0, 2.0)
    cases = {
        '{"x_m": 1, "y_m": 2, "yaw_deg": 3, "sigma_xy_m": 1}': "sigma_yaw_deg: missing",
        '{"x_m": 1, "y_m": 2, "yaw_deg": 3, "sigma_xy_m": -1, "sigma_yaw_deg": 2}': "sigma_xy_m",
        '{"x_m": "a", "y_m": 2, "yaw_deg": 3, "sigma_xy_m": 1, "sigma_yaw_deg": 2}': "x_m",
        '{"x_m": 1, "y_m": 2, "yaw_deg": 3, "sigma_xy_m": 1, "sigma_yaw_deg": 2, "lat": 5}': "lat",
        "[1, 2]": "JSON object",
        "{not json": "not JSON",
    }
    for text, field in cases.items():
        good.write_text(text)
        with pytest.raises(CampaignError, match=field):
            SitePrior.load(good)
    assert sidecar_path("a/dive07.bag") == Path("a/dive07.site.json")
    # A dive without a fix names the file to write.
    folder = tmp_path / "dive"
    shutil.copytree(campaign[3][0], folder)
    (folder / DIVE_PRIOR_FILE).unlink()
    with pytest.raises(CampaignError, match="site_prior.json"):
        find_dives([folder])
    with pytest.raises(CampaignError, match="neither a campaign"):
        find_dives([tmp_path])
    with pytest.raises(CampaignError, match="twice|named"):
        find_dives([campaign[3][0], campaign[3][0]])


def test_mapper_merge_command(campaign, tmp_path, capsys):
    folders = campaign[3]
    out = tmp_path / "site"
    assert main(["merge", str(folders[0]), str(folders[1]), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "merged 2 dives" in printed and "1 of 1 overlapping dive pairs aligned" in printed
    assert main(["merge", str(folders[0]), "--out", str(out), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    # A dive that meets no other stays where its fix puts it.
    alone = merge_dives([folders[0]], tmp_path / "alone", progress=False, processes=1)
    assert (alone.pairs, alone.matches) == ([], [])
    assert np.allclose(alone.poses[0], alone.fixes[0], atol=1e-6)
    assert main(["simulate", "--campaign", "0", "--out", str(tmp_path / "c")]) == 2
