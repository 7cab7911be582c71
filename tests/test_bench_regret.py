"""`hil-tune bench regret --update` re-runs some methods into a committed result and keeps the
others' traces, so one method's change does not re-run every method's trials."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hil_bridge.cli import main
from hil_bridge.commands.bench.regret import read_result

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--studies", "study1", "--trials", "1", "--n-hf", "3"]


def test_update_adds_a_method_and_keeps_the_others_traces(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)  # the LF sets and optima.json are read from bench/results/
    out = tmp_path / "r.json"
    assert main(["bench", "regret", *SMALL, "--methods", "sfgp", "--out", str(out)]) == 0
    first, first_meta, _ = read_result(out)
    # the kept method's trace is made different from what a re-run would give, so that keeping
    # it cannot be confused with running it again
    first["study1"]["sfgp"][0][-1] = -1.0
    out.write_text(json.dumps(first))

    assert main(["bench", "regret", *SMALL, "--methods", "ar1", "--out", str(out),
                 "--update"]) == 0
    result, meta, failures = read_result(out)
    assert result["study1"]["sfgp"] == first["study1"]["sfgp"]
    assert len(result["study1"]["ar1"]) == 1 and len(result["study1"]["ar1"][0]) == 3
    assert set(meta["summary"]["study1"]) == {"sfgp", "ar1"}
    assert set(failures["study1"]) == set(meta["failed_proposals_total"]["study1"]) == {
        "sfgp", "ar1"}
    assert set(meta["proposal_seconds_median"]["study1"]) == {"sfgp", "ar1"}
    assert meta["command"] == first_meta["command"]
    assert meta["updates"] == [
        "hil-tune bench regret --studies study1 --methods ar1 --trials 1 --n-hf 3 --update"]
    capsys.readouterr()

    before = out.read_text()
    assert main(["bench", "regret", "--studies", "study1", "--trials", "2", "--n-hf", "3",
                 "--methods", "ar1", "--out", str(out), "--update"]) == 2
    assert "--update: " in (err := capsys.readouterr().err) and "--trials 1, not 2" in err
    assert out.read_text() == before  # refused before any work, nothing rewritten


def test_update_without_an_existing_result_says_so(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    out = tmp_path / "r.json"
    assert main(["bench", "regret", *SMALL, "--methods", "ar1", "--out", str(out),
                 "--update"]) == 2
    assert "--update: cannot read the existing result" in capsys.readouterr().err
    assert not out.exists()


def test_the_median_interval_covers_the_median_as_often_as_it_says():
    # The interval is what a reader of a 10-trial regret median compares methods by, so its
    # stated coverage must be the true one on a skewed distribution with a known median.
    from tuner.bench.regret import median_interval

    rng = np.random.default_rng(0)
    for n, stated in ((10, 1 - 22 / 1024), (5, 1 - 2 / 32)):
        hits, reps = 0, 4000
        for _ in range(reps):
            lo, hi, cover = median_interval(rng.exponential(size=n))
            hits += lo <= np.log(2) <= hi  # the exponential's median
        assert cover == stated
        assert abs(hits / reps - stated) < 0.015
