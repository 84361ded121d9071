"""`autopilot soak` on the real daemon in-process: faults of every kind thrown at it, its invariants
checked every tick; and the checks themselves catch a daemon that breaks them."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from autopilot.config import load_config
from autopilot.offline import soak
from autopilot.runtime.commander import FenceFailsafe
from autopilot.runtime.daemon import Daemon


@pytest.mark.scenario
def test_a_simulated_hour_of_dense_faults_breaks_no_invariant(tmp_path):
    # A fault every 20 s on average: every kind comes up many times in the hour (seed 3).
    result = soak.Soak(load_config(), seed=3, mean_gap_s=20.0, state_dir=tmp_path).run(3600.0)
    assert result["invariant_violation_counts"] == dict.fromkeys(soak.INVARIANTS, 0), result["invariant_violations"]
    assert set(result["faults_injected"]) >= set(soak.FAULTS), result["faults_injected"]
    restarts = result["faults_injected"]["restart"]
    assert abs(result["ticks"] - (360000 - 2 * 100 * restarts)) <= restarts + 1  # 2 s down at each restart
    assert result["mission_items_reached"] > 0 and result["armed_fraction"] > 0.3


@pytest.mark.scenario
def test_the_checks_catch_a_daemon_that_keeps_its_thrust_through_a_sensor_fault(tmp_path, monkeypatch):
    write = Daemon._write

    def broken(self, n_rps, by):  # thrust whatever was decided
        write(self, [1.0] * 4, "control")

    monkeypatch.setattr(Daemon, "_write", broken)
    s = soak.Soak(load_config(), seed=5, mean_gap_s=1e9, state_dir=tmp_path)  # no fault of its own
    s.vessel.position = lambda t_s, fix: None if t_s > 130.0 else fix  # the fixes stop at 130 s
    result = s.run(40.0)
    counts = result["invariant_violation_counts"]
    assert counts["thrust_without_estimate"] > 0 and counts["thrust_in_sensor_fault"] > 0
    first = result["invariant_violations"]["thrust_in_sensor_fault"][0]
    assert first["seed"] == 5 and 130.5 < first["t_s"] < 131.0  # stale 0.5 s after the last fix


def _one_fence_fault(monkeypatch, tmp_path, seed: int = 5) -> soak.Soak:
    """A soak whose only fault is a fence breach from 20 s into its run (after the minute to settle)
    for 30 s."""
    monkeypatch.setattr(soak, "schedule", lambda rng, start_s, end_s, gap_s: [(start_s + 20.0, "fence_breach", 30.0)])
    return soak.Soak(load_config(), seed=seed, mean_gap_s=1e9, state_dir=tmp_path)


@pytest.mark.scenario
def test_a_fence_fault_sends_the_vessel_home_and_the_mission_resumes_once_it_is_cleared(tmp_path, monkeypatch):
    s = _one_fence_fault(monkeypatch, tmp_path)
    result = s.run(140.0)
    assert result["invariant_violation_counts"] == dict.fromkeys(soak.INVARIANTS, 0), result["invariant_violations"]
    assert result["faults_injected"] == {"fence_breach": 1}
    texts = s.vessel.ground.texts()
    breached = [t for t in texts if t.startswith("Fence breached: inside exclusion circle 1")]
    assert len(breached) == 1 and "Mode RTL (fence breached)" in texts, texts
    d = s.vessel.daemon  # after it: the fence cleared and off, armed in AUTO again
    assert d.fence_items == [] and not d.commander.fence.enabled and not d.commander.fence.breached
    assert d.armed and d.commander.mode.name == "AUTO"
    assert json.loads((tmp_path / "fence.json").read_text())["items"] == []  # whole, and the cleared fence


@pytest.mark.scenario
def test_the_checks_catch_a_daemon_blind_to_its_fence(tmp_path, monkeypatch):
    monkeypatch.setattr(Daemon, "_check_fence", lambda self, now_s, nav, live: None)
    result = _one_fence_fault(monkeypatch, tmp_path).run(140.0)
    counts = result["invariant_violation_counts"]
    assert counts["breach_missed"] > 0 and counts["mission_in_breach"] == 0, counts
    first = result["invariant_violations"]["breach_missed"][0]
    assert 180.0 + soak.BREACH_WITHIN_S < first["t_s"] < 181.0 + soak.BREACH_WITHIN_S, first  # the fault at 180 s


@pytest.mark.scenario
def test_the_checks_catch_a_daemon_that_sails_its_mission_through_a_breach(tmp_path, monkeypatch):
    monkeypatch.setattr(FenceFailsafe, "mode", lambda self, home_set: None)  # says it, acts as "report"
    result = _one_fence_fault(monkeypatch, tmp_path).run(140.0)
    counts = result["invariant_violation_counts"]
    assert counts["mission_in_breach"] > 0 and counts["breach_missed"] == 0, counts


@pytest.mark.scenario
def test_the_command_line_writes_the_result_and_exits_non_zero_only_on_a_violation(tmp_path):
    out = tmp_path / "soak.json"
    done = subprocess.run([sys.executable, "-m", "autopilot.cli", "soak", "--days", "0.0003", "--seed", "7",
                           "--json", str(out)], capture_output=True, text=True, timeout=600)
    result = json.loads(out.read_text())
    assert done.returncode == 0, done.stderr
    assert result["simulated_days"] == pytest.approx(0.0003) and result["seed"] == 7 and result["wall_s"] > 0
    assert set(result["invariant_violations"]) == set(soak.INVARIANTS) and "faults_injected" in result
    bad = subprocess.run([sys.executable, "-m", "autopilot.cli", "soak", "--days", "-1"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "--days" in bad.stderr


@pytest.mark.scenario
def test_days_split_over_seeds_run_as_processes_and_merge(tmp_path):
    out = tmp_path / "split.json"
    done = subprocess.run([sys.executable, "-m", "autopilot.cli", "soak", "--days", "0.0036", "--parts", "3", "--jobs",
                           "2", "--seed", "20", "--mean-gap-s", "10", "--json", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    parts = result["parts"]
    assert [p["seed"] for p in parts] == result["seeds"] == [20, 21, 22]
    # 104 s each: a minute to settle, then a fault every 10 s on average
    assert result["simulated_days"] == pytest.approx(0.0036) and all(p["simulated_days"] == pytest.approx(0.0012)
                                                                     for p in parts)
    assert result["ticks"] == sum(p["ticks"] for p in parts)
    # Each part says what ran it, so a resumed run can tell its parts ran the same code.
    assert result["code_digests"] == [soak.code_digest()]
    assert all(p["config_digest"] == soak.config_digest(None, []) and p["mean_gap_s"] == 10.0 for p in parts)
    faults = {}
    for p in parts:
        for kind, n in p["faults_injected"].items():
            faults[kind] = faults.get(kind, 0) + n
    assert result["faults_injected"] == faults and sum(faults.values()) > 0
    assert done.stdout.count("soak: seed ") == 3
    assert [json.loads((tmp_path / f"split.seed{seed}.json").read_text()) for seed in (20, 21, 22)] == parts

    # Stopped with a part missing, resumed: only that part runs again, and (seeded) the same way.
    (tmp_path / "split.seed21.json").unlink()
    again = subprocess.run([sys.executable, "-m", "autopilot.cli", "soak", "--days", "0.0036", "--parts", "3", "--jobs",
                            "2", "--seed", "20", "--mean-gap-s", "10", "--json", str(out), "--resume"],
                           capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert "resuming: 2 of 3 parts done" in again.stdout and again.stdout.count("soak: seed ") == 1
    resumed = json.loads(out.read_text())
    assert resumed["parts_resumed"] == [20, 22] and resumed["seeds"] == [20, 21, 22]
    assert resumed["faults_injected"] == result["faults_injected"] and resumed["ticks"] == result["ticks"]
    # A part of another run (other days per part) beside OUT is a clear error, not merged.
    other = subprocess.run([sys.executable, "-m", "autopilot.cli", "soak", "--days", "0.0072", "--parts", "3",
                            "--seed", "20", "--json", str(out), "--resume"], capture_output=True, text=True, timeout=120)
    assert other.returncode == 2 and "split.seed20.json is a part of another run" in other.stderr, other.stderr


def _part(seed: int, **fields) -> dict:
    """A part's result as `autopilot soak --parts` writes it, with only what parts_done reads."""
    return {"simulated_days": 0.25, "seed": seed, "mean_gap_s": 90.0, "code_digest": soak.code_digest(),
            "config_digest": soak.config_digest(None, []), **fields}


def test_a_resumed_run_takes_only_parts_of_the_same_code_config_and_faults(tmp_path):
    out = tmp_path / "week.json"
    soak.part_path(out, 100).write_text(json.dumps(_part(100)))
    assert list(soak.parts_done(out, 1.0, 100, 4)) == [100]
    for fields, why in (({"code_digest": "0123456789abcdef"}, "other code: code_digest 0123456789abcdef"),
                        ({"code_digest": None}, "other code: code_digest not recorded"),
                        ({"config_digest": soak.config_digest(None, ["loop.rate_hz=50"])}, "vessel file or overrides"),
                        ({"mean_gap_s": 20.0}, "a fault every 20 s, not 90"),
                        ({"simulated_days": 0.5}, "0.5 days")):
        soak.part_path(out, 101).write_text(json.dumps(_part(101, **fields)))
        with pytest.raises(ValueError, match="week.seed101.json is a part of another run") as refused:
            soak.parts_done(out, 1.0, 100, 4)
        assert why in str(refused.value)
    soak.part_path(out, 101).write_text(json.dumps(_part(101)))
    assert list(soak.parts_done(out, 1.0, 100, 4)) == [100, 101]
    with pytest.raises(ValueError, match="vessel file or overrides"):  # the same parts, another vessel file
        soak.parts_done(out, 1.0, 100, 4, config_path="configs/realistic.toml")


def test_the_code_digest_follows_every_source_file_and_nothing_else(tmp_path):
    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    (package / "a.py").write_text("x = 1\n")
    (package / "sub" / "b.py").write_text("y = 2\n")
    before = soak.code_digest([package])
    (package / "notes.md").write_text("not code")
    assert soak.code_digest([package]) == before
    (package / "sub" / "b.py").write_text("y = 3\n")
    assert soak.code_digest([package]) != before
    (package / "sub" / "b.py").write_text("y = 2\n")
    assert soak.code_digest([package]) == before
    (package / "sub" / "b.py").rename(package / "b.py")  # the same bytes elsewhere is other code
    assert soak.code_digest([package]) != before
    assert len(soak.code_digest()) == 16 and soak.code_digest() == soak.code_digest()


def test_a_resumed_runs_time_a_day_counts_only_the_parts_it_ran():
    def result(seed):
        return {"seed": seed, "ticks": 100, "simulated_s": 0.25 * soak.DAY_S, "cpu_s": 600.0, "armed_fraction": 1.0,
                "faults_injected": {"restart": 1}, "mission_items_reached": 2,
                "invariant_violation_counts": dict.fromkeys(soak.INVARIANTS, 0),
                "invariant_violations": {name: [] for name in soak.INVARIANTS}}

    parts = [result(s) for s in range(4)]
    assert soak.merge(parts, 1200.0)["wall_s_per_simulated_day"] == pytest.approx(1200.0)
    # Three parts resumed, one run in 600 s: a day costs 2400 s, not 600.
    resumed = soak.merge(parts, 600.0, ran_s=0.25 * soak.DAY_S)
    assert resumed["simulated_days"] == 1.0 and resumed["wall_s_per_simulated_day"] == pytest.approx(2400.0)
    assert soak.merge(parts, 1.0, ran_s=0.0)["wall_s_per_simulated_day"] is None  # all resumed: no rate
