"""companion.demo.command_timing: when each logged command acted on the plant, from the
simulator's ground truth. The live-flight tests (fuzzed and impaired links) judge lockstep by it,
so it must neither invent a late command nor lose the rows after one that never acted."""
import numpy as np

from companion.demo import command_timing


def _flight(n: int = 400, lag_ms: int = -2010, seed: int = 0):
    rng = np.random.default_rng(seed)
    U = 2.5 + rng.uniform(-0.5, 0.5, (n, 6))
    t_boot = 2710.0 + 10.0 * np.arange(n)
    gt = {"t_s": (t_boot + lag_ms) / 1000.0}
    gt.update({f"u{i + 1}_n": U[:, i].copy() for i in range(6)})
    log = {"t_boot_ms": t_boot}
    log.update({f"u{i + 1}": U[:, i].copy() for i in range(6)})
    return log, gt


def test_commands_that_act_when_planned_have_one_lag():
    log, gt = _flight()
    ct = command_timing(log, gt, 6)
    assert ct["found"] == ct["rows"] == 400 and ct["lag_mode_ms"] == -2010 and ct["at_mode"] == 1.0, ct


def test_a_command_that_never_acted_does_not_match_a_later_equal_one():
    # row 100's command was superseded before a step took it (the plant stepped on the held
    # command instead) and a steady hover repeats it 10 s later: the rows between still match
    log, gt = _flight()
    for i in range(6):
        gt[f"u{i + 1}_n"][100] = gt[f"u{i + 1}_n"][99]
        gt[f"u{i + 1}_n"][300] = log[f"u{i + 1}"][100]
    ct = command_timing(log, gt, 6)
    assert ct["found"] >= 397 and ct["at_mode"] == 1.0 and ct["max_off_ms"] == 0, ct


def test_a_second_step_for_one_state_shows_as_a_late_lag():
    # from row 200 on every command acts one step (10 ms) after the step it was planned for
    log, gt = _flight()
    for i in range(6):
        u = gt[f"u{i + 1}_n"]
        u[201:] = u[200:-1].copy()
    ct = command_timing(log, gt, 6)
    assert ct["found"] >= 398 and abs(ct["at_mode"] - 0.5) < 0.01 and ct["max_off_ms"] == 10, ct
