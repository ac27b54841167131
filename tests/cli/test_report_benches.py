"""The report's reference benchmarks (bench/suite.py): each runs as its own process; its table, JSON and status
are kept, a missing data set is a skip with its reason, a failing benchmark does not stop the others."""

import os
import time
from pathlib import Path

import pytest

from bench.suite import SUITE, BenchSpec, bench_command, missing_data, run_bench, run_suite
from services.cli.report import bench_sections, run_report
from shared.errors import InputError


def _spec(mode: str, data: tuple[str, ...] = ()) -> BenchSpec:
    return BenchSpec(name=f"fake_{mode}", module="tests.cli.fake_bench", what="a stand-in", data=data,
                     full=("{json}", mode), quick=("{json}", mode))


def test_ok_failed_and_skipped_runs(tmp_path: Path):
    ok = run_bench(_spec("ok"), tmp_path, quick=True, demo=None, timeout_s=60)
    assert ok.status == "ok" and ok.results == {"value": 1.5}
    assert ok.table.splitlines()[-1] == "first 1.5" and "wrote" not in ok.table
    failed = run_bench(_spec("fail"), tmp_path, quick=True, demo=None, timeout_s=60)
    assert failed.status == "failed" and "the benchmark broke" in failed.reason and failed.results is None
    skipped = run_bench(_spec("ok", data=("no_such_data_set",)), tmp_path, quick=True, demo=None, timeout_s=60)
    assert skipped.status == "skipped" and "no_such_data_set not present" in skipped.reason
    md = "\n".join(bench_sections([ok, failed, skipped]))
    assert "| fake_ok | a stand-in | ok |" in md and "the benchmark broke" in md and "first 1.5" in md


def test_suite_names_its_data_and_fills_its_arguments(tmp_path: Path):
    assert len({s.name for s in SUITE}) == len(SUITE)
    demo_benches = [s for s in SUITE if s.needs_demo]
    assert demo_benches and all("{demo}" in " ".join(s.quick) for s in demo_benches)
    cmd = bench_command(demo_benches[0], True, tmp_path / "x.json", tmp_path / "w", tmp_path / "demo")
    assert "{" not in " ".join(cmd) and str(tmp_path / "demo") in " ".join(cmd)
    assert missing_data(SUITE[0], shared_data=tmp_path) is not None  # nothing under an empty folder


def test_a_hanging_benchmark_is_stopped_with_its_children_and_the_budget_skips_the_rest(tmp_path: Path):
    runs = run_suite(tmp_path, quick=True, timeout_s=3, budget_s=40, progress=False,
                     suite=(_spec("hang"), _spec("badjson"), _spec("ok")))
    hung, bad, ok = runs
    assert hung.status == "timed_out" and "first 1.5" in hung.table
    child = int((tmp_path / "fake_hang.json.child").read_text())
    for _ in range(50):  # the child was killed with the benchmark's process group
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        pytest.fail(f"the benchmark's child {child} outlived the timeout")
    assert bad.status == "failed" and "does not read as JSON" in bad.reason
    assert ok.status == "ok"
    spent = run_suite(tmp_path, quick=True, timeout_s=3, budget_s=32, progress=False,
                      suite=(_spec("hang"), _spec("ok")))
    assert spent[0].status == "timed_out" and spent[1].status == "skipped" and "budget is spent" in spent[1].reason


def test_the_report_refuses_an_unknown_benchmark_before_running_anything(tmp_path: Path):
    with pytest.raises(InputError, match="no_such_bench"):
        run_report(tmp_path / "report", quick=True, benches={"no_such_bench"})
    assert not (tmp_path / "report").exists()
