"""tools/cycle_time.py: its figures from known attempts, and runs it refuses."""

import pytest

from tools import cycle_time as ct


def test_summary_counts_the_whole_run_and_medians_only_successes():
    obs = ct.Phases()

    class Res:
        def __init__(self, verdict, cycle, attempted=True, **ph):
            self.verdict, self.attempted = verdict, attempted
            self.phases = {"cycle": cycle, **ph}

    class Sup:
        class devices:
            class clock:
                t = 0.0

                @classmethod
                def now(cls):
                    return cls.t

    for t, res in [(2.0, Res("success", 2.0, approach=0.6, charged=0.1)),
                   (3.5, Res("failure", 1.5, approach=0.5)),
                   (4.0, Res("nothing", 0.5, attempted=False)),      # not an attempt
                   (6.6, Res("success", 2.6, approach=0.8, charged=0.3, prefetched=1.0))]:
        Sup.devices.clock.t = t
        obs(Sup, res)
    s = ct.summary(obs)
    assert s["attempts"] == 3 and s["successes"] == 2
    assert s["cycle_success_s"] == pytest.approx(2.3)         # median of 2.0 and 2.6
    assert s["cycle_attempt_s"] == pytest.approx(2.0)
    assert s["phases_success_s"]["approach"] == pytest.approx(0.7)
    assert s["phases_success_s"]["charged"] == pytest.approx(0.2)
    assert s["prefetched_share"] == pytest.approx(1 / 3, abs=1e-3)
    # the clock from the first cycle's start (0.0) to the last attempt (6.6 s)
    assert s["sim_s"] == pytest.approx(6.6)
    assert s["attempts_per_hour"] == round(3600 * 3 / 6.6)
    assert s["picks_per_hour"] == round(3600 * 2 / 6.6)


@pytest.mark.parametrize("argv", [["--arms", "fast"], ["--arms", ""], ["--attempts", "2"],
                                  ["--config", str(ct.ex.ROOT / "config" / "sim-wire.toml")]])
def test_runs_that_cannot_mean_what_they_report_are_refused(tmp_path, argv):
    with pytest.raises(SystemExit) as e:
        ct.main([*argv, "--out", str(tmp_path)])
    assert e.value.code == 2
    assert not any(tmp_path.iterdir())          # refused before anything ran


def test_only_an_all_sim_cell_runs_on_a_simulated_clock():
    root = ct.ex.ROOT / "config"
    assert ct.lockstep(root / "sim.toml")
    assert not ct.lockstep(root / "sim-wire.toml")
    assert not ct.lockstep(root / "sim-wire-grbl.toml")
