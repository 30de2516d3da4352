"""The benchmark's cost bookkeeping (`benchmarks.measure`): which curriculum calls the
components section times, and how the loop's FLOPs per env step count each of them at
its own period."""

import pytest

from benchmarks import measure


def test_the_components_time_megas_omega_call_beside_its_own_calls(monkeypatch):
    """MEGA's proposal and refit as configured (OMEGA off), then OMEGA's estimate, which
    only `mega.omega=true` schedules."""
    monkeypatch.setitem(measure.SAC_SETTINGS, "tiny", ([8], 16, 2))
    names = [name for name, *_ in measure.curriculum_calls("dc_motor", "tiny", "sac", "mega")]
    assert names == ["mega_proposal", "mega_learn", "mega_omega"]


def test_the_components_time_the_agent_update_the_loop_makes(monkeypatch):
    """The agent's update row under the defaults (an actor average kept, a schedule):
    the bare `agent.update` dropped the average from the carried state, and the timed
    scan refused it."""
    monkeypatch.setitem(measure.SAC_SETTINGS, "tiny", ([8], 16, 2))
    rows = measure.component_costs("dc_motor", "tiny", peak_gflops=100.0, fused=2,
                                   curricula=())
    assert [row["component"] for row in rows] == ["sac_update", "act"]
    assert all(row["ms"] > 0 and row["gflop"] > 0 for row in rows)


COMPONENTS = [{"component": name, "gflop": gflop} for name, gflop in
              [("sac_update", 2.0), ("act", 0.5), ("mega_proposal", 40.0),
               ("mega_learn", 10.0), ("mega_omega", 300.0)]]
SCHEDULE = {"gradient_steps": 1, "sac_train_every": 4, "episode_length": 200}


@pytest.mark.parametrize("calls, omega_gflop", [
    ({"learn": 1000, "omega": 100_000}, 300.0 / 100_000),
    ({"learn": 1000}, 0.0),  # OMEGA off: its timed call is not in the loop's schedule
])
def test_flops_per_env_step_counts_each_scheduled_call_at_its_period(calls, omega_gflop):
    loop = {"curriculum": "mega", "schedule": {**SCHEDULE, "curriculum_calls": calls}}
    by_hand = 2.0 / 4 + 0.5 + 40.0 / 200 + 10.0 / 1000 + omega_gflop
    assert measure.flops_per_env_step(COMPONENTS, loop) == pytest.approx(by_hand * 1e9)


def test_flops_per_env_step_reads_result_files_from_before_scheduled_calls():
    """Older result files name the model's period `learn_every` and nothing else."""
    loop = {"curriculum": "mega", "schedule": {**SCHEDULE, "learn_every": 1000}}
    by_hand = 2.0 / 4 + 0.5 + 40.0 / 200 + 10.0 / 1000
    assert measure.flops_per_env_step(COMPONENTS, loop) == pytest.approx(by_hand * 1e9)


def test_the_loop_section_has_toy_maze_rows_that_build(monkeypatch):
    """`benchmarks.run`'s loop rows by default cover the toy maze beside the DC motor and
    the MJX maze, at 1 and 16 runs; the toy maze's loop program of a batch builds and
    steps (nothing is timed here)."""
    from benchmarks import run

    monkeypatch.setattr("sys.argv", ["benchmarks.run"])
    args = run.parse_args()
    assert {"dc_motor", "point_maze/square21", "toy_maze"} <= set(args.envs)
    assert {1, 16} <= set(args.runs)
    monkeypatch.setitem(measure.SAC_SETTINGS, "tiny", ([8], 16, 2))
    for runs in (2,):  # a batch of runs (16 compiles the same program, slower)
        program = measure.loop_program("toy_maze", "uniform", "tiny", runs, 100)
        state = program.program.init(program.keys, program.hp)
        state, _ = program.step(state)
        assert int(state.env_steps) == program.iterations * program.config.num_envs
