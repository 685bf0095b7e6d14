"""`riftd bench fusion`'s estimators through their typed seams: every estimator, the peers included (through
riftd.cli.bench.peers), returns one unit quaternion per sample; a peer that raises leaves NaN rows; bad
sections are refused by name; the clipped section runs each level and writes its table and plot."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from riftd.cli.bench import peers
from riftd.cli.bench.fusion_estimators import estimator_inputs, estimators, timed
from riftd.cli.main import main
from riftd.sim import motion as sy


def test_every_estimator_gives_one_unit_quaternion_per_sample() -> None:
    stream = sy.motion(0.5, 1000.0, seed=3)
    gyr, acc, mag, t = estimator_inputs(stream.samples)
    ests = estimators(with_peers=True)
    names = [e.name for e in ests]
    assert names[:4] == ["riftd 6D", "riftd 9D", "vqf 6D (direct)", "vqf 9D (direct)"]
    for mod, name in (("imufusion", "imufusion"), ("ahrs", "ahrs Madgwick"), ("ahrs", "ahrs Mahony")):
        assert (name in names) == peers.installed(mod)
    for est in ests:
        q, cpu = timed(est, gyr.copy(), acc.copy(), mag.copy(), t.copy(), 1000.0)
        assert q.shape == (len(gyr), 4) and q.dtype == np.float64 and cpu >= 0, est.name
        assert np.all(np.isfinite(q)), est.name
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6, err_msg=est.name)


def test_a_peer_that_raises_fails_from_that_sample_on() -> None:
    calls: list[int] = []

    def step(k: int) -> peers.F64:
        calls.append(k)
        if k == 3:
            raise ValueError("a peer's own failure")
        return np.array([1.0, 0.0, 0.0, 0.0])

    q = peers._guarded_loop(6, step)
    assert calls == [0, 1, 2, 3]
    assert np.all(q[:3] == [1.0, 0.0, 0.0, 0.0]) and np.all(np.isnan(q[3:]))


def test_an_unknown_section_is_refused_by_name(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(
            ["bench", "fusion", "--only", "synthetic,nope", "--out", str(tmp_path), "--broad", str(tmp_path)]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "--only: unknown section(s) ['nope']" in err and "throughput" in err


def test_the_clipped_section_runs_every_level_and_writes_its_table_and_plot(
    broad_dir: Path, tmp_path: Path
) -> None:
    """``--only clipped`` on the first 12k samples of trial 15: every level is a decoded capture (the
    Range report says 2 g where a DK2 ramp does, nothing at 2.5 g), every strategy has a figure."""
    pytest.importorskip("h5py")
    from riftd.cli.bench import fusion_clipped as fc

    res = fc.bench_clipped(broad_dir, with_peers=False, max_samples=12000)
    trial = res["15_undisturbed_fast_translation_A"]
    assert list(trial) == ["unclipped", "2g", "2.5g", "3g", "4g"]
    for key in ("2g", "4g"):
        rows = trial[key]["rows"]
        assert {"riftd 6D", "riftd 6D, short-peak rebuild only", "vqf 6D, clipped events gated"} <= set(rows)
        assert all(np.isfinite(r["inclination"]) for r in rows.values())
    md = "\n".join(fc.clipped_md({"clipped": res}))
    assert "| riftd 6D | " in md and "±2.5g" in md
    if importlib.util.find_spec("matplotlib") is not None:
        files = fc.plot_clipped({"clipped": res}, tmp_path)
        assert files and Path(files[0]).stat().st_size > 0
