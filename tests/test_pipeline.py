"""python -m experiments all: the table of steps and how it is run."""

from __future__ import annotations

import importlib

import pytest

pipeline = importlib.import_module("experiments.__main__")


def test_every_experiment_is_a_step_once_in_report_order():
    names = [step.name for step in pipeline.steps()]
    assert len(set(names)) == len(names)
    assert names[: 1 + len(pipeline.SINGLE)] == ["theory", *pipeline.SINGLE]
    others = [
        f"{name}_{texture}"
        for texture in pipeline.OTHER_TEXTURES
        for name in pipeline.TEXTURE_EXPERIMENTS
    ]
    assert names[1 + len(pipeline.SINGLE) : 1 + len(pipeline.SINGLE) + len(others)] == others
    assert names[-5:] == ["gap_run", "calibration", "stream", "benchmark", "gap_sweep"]
    # What times itself or spreads over the cores itself runs alone; what renders gets a rig.
    alone = {step.name for step in pipeline.steps() if step.alone}
    assert alone == {"benchmark", "gap_sweep"}
    rig = {step.name for step in pipeline.steps() if step.rig}
    assert rig == {*pipeline.SINGLE, *others, "gap_run", "stream"}


def test_steps_run_in_table_order_of_timings_with_one_line_each(monkeypatch, tmp_path, capsys):
    ran = []

    def step(name):
        def run(results, worker):
            assert worker is None  # no step here asks for a rig
            ran.append(name)
            print("chatter that only --verbose shows")
            return f"{name}: done"

        return pipeline.Step(name, run, alone=name == "c")

    monkeypatch.setattr(pipeline, "steps", lambda sweep_runs: (step("a"), step("c"), step("b")))
    timings = pipeline.run_steps(tmp_path, sweep_runs=1, jobs=1, verbose=False)
    assert list(timings) == ["a", "c", "b"]  # the table's order, whatever ran first
    assert ran == ["a", "b", "c"]  # the alone step last
    out = capsys.readouterr().out
    assert "chatter" not in out
    assert [line.split(" (")[0] for line in out.splitlines()] == ["a: done", "b: done", "c: done"]


def test_bad_job_counts_are_refused():
    with pytest.raises(SystemExit):
        pipeline.main(["all", "--jobs", "0"])
    with pytest.raises(SystemExit):
        pipeline.main(["all", "--sweep-runs", "0"])
