"""bench/farm_scaling's job timeline and critical path from worker task logs: the final stage split
at its verification task, and the verification barrier on the critical path."""
from __future__ import annotations

from bench.farm_scaling import makespan, task_cpu, timeline


def log(kind, task, start, end, cpu, worker="w:1", outcome="committed"):
    return {"kind": kind, "task": task, "start": start, "end": end, "cpu_seconds": cpu, "worker": worker,
            "outcome": outcome}


TASKS = [
    log("pilot", "p0", 1.0, 2.0, 1.0), log("pilot", "p1", 1.0, 2.0, 1.0, "w:2"),
    log("schedule", "s0", 2.0, 2.5, 0.5, outcome="scheduled"),
    log("final", "f0", 2.5, 4.5, 2.0), log("final", "f1", 2.5, 4.5, 2.0, "w:2"),
    log("verify", "v0", 4.5, 4.7, 0.2, outcome="verified"),
    log("final", "f2", 4.7, 5.7, 1.0), log("final", "f3", 4.7, 5.2, 0.5, "w:2"),
]


def test_the_final_stage_is_split_at_the_verification_task():
    rows = {what.strip(): (sec, note) for what, sec, note in
            timeline({"submitted": 0.5, "finished": 5.8, "fetch": 0.1}, TASKS)}
    assert rows["final stage"][0] == 3.2
    assert rows["of it: first round, to the verification task"][0] == 2.0
    assert abs(rows["of it: verification task"][0] - 0.2) < 1e-12 and "0.20 CPU s" in rows["of it: verification task"][1]
    assert abs(rows["of it: top-up, after it"][0] - 1.0) < 1e-12 and rows["of it: top-up, after it"][1] == "2 tasks"
    assert abs(rows["wall"][0] - 5.4) < 1e-12


def test_the_critical_path_waits_at_the_verification_barrier():
    cpu = task_cpu(TASKS)
    assert cpu["final"] == [2.0, 2.0] and cpu["verify"] == [0.2] and cpu["topup"] == [1.0, 0.5]
    # pilot 1 + schedule 0.5 + first round 2 + verify 0.2 + top-up 1 on two workers
    assert abs(makespan(cpu, 2) - 4.7) < 1e-12
    assert abs(makespan(cpu, 1) - 8.2) < 1e-12  # 2 + 0.5 + 4 + 0.2 + 1.5
    without = [t for t in TASKS if t["kind"] != "verify"]
    assert "topup" not in task_cpu(without) and not any("of it" in r[0] for r in
                                                         timeline({"submitted": 0.5, "finished": 5.8, "fetch": 0.1}, without))
