"""sar demo's mission time limit: wall time with the wall clock, sim time in lockstep."""
from sar_app.config import load_config
from sar_app.demo_monitor import MissionTimeLimit


def _cfg(clock, speed):
    return load_config(env={}, overrides=[f'run.clock="{clock}"', f"run.speed={speed}"])


def test_wall_clock_runs_stop_at_the_wall_timeout():
    lim = MissionTimeLimit(_cfg("wall", 1.0), 600.0, wall0=0.0)
    lim.sim_time(100.0, 10.0)
    assert not lim.reached(599.0) and lim.reached(600.0)


def test_lockstep_on_a_slow_machine_flies_to_the_end():
    """At a x4 ceiling, 600 s buy 2400 s of sim time, however long the machine takes."""
    lim = MissionTimeLimit(_cfg("lockstep", 4.0), 600.0, wall0=0.0)
    wall = 0.0
    for k in range(1, 3000):          # a machine at x1 instead of x4: 1 sim s per wall s
        wall = float(k)
        lim.sim_time(1.0 + k, wall)
        if lim.reached(wall):
            break
    assert wall > 600.0 and 2399.0 <= wall <= 2401.0   # the sim budget ended it, not the wall


def test_lockstep_with_a_stalled_clock_gives_up():
    lim = MissionTimeLimit(_cfg("lockstep", 0.0), 600.0, wall0=0.0)
    lim.sim_time(50.0, 20.0)
    assert not lim.reached(20.0 + MissionTimeLimit.STALL_S - 1)
    assert lim.reached(20.0 + MissionTimeLimit.STALL_S)
    assert lim.sim_budget_s == 600.0 * MissionTimeLimit.NO_CEILING_FACTOR
