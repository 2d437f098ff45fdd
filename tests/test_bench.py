"""Tests of bench.py: the throughput table, the FLOP count, the profile, the methods' speed."""
import numpy as np
import pytest

import bench


def test_throughput_table_has_a_row_per_setting():
    table = bench.throughput(seconds=0.2, batches=[32], threads=[1], devices=["cpu"])
    lines = table.splitlines()
    assert len(lines) == 4
    for line, backbone in zip(lines[2:], ("td3bc", "iql")):
        assert line.startswith(f"| cpu | 1 | 32 | {backbone} |")
        rate, reference_rate = (float(x) for x in line.split("|")[5:7])
        assert rate > 0 and reference_rate > 0


def test_gflop_count_matches_the_fact_sheet_scale():
    # CarRun at batch 512: about 1.2 GFLOP of matmul work per update with a single cost critic, 6% of it the
    # relabel's Q_c forward after the FQE step (Algorithm 1's order)
    assert bench.update_gflop(512, 7, 2, 256) == pytest.approx(1.22, abs=0.02)


def test_profile_reports_the_matmul_share():
    text = bench.profile_update(batch=32, updates=3)
    share = float(text.split("matmul share of the update's time: ")[1].split("%")[0])
    assert 0 < share <= 100 and "aten::" in text


def test_profile_takes_any_method_and_batch_and_defaults_to_carl_at_512():
    text = bench.profile_update("BC-Safe", batch=16, updates=3)
    assert text.startswith("BC-Safe at batch 16, 3 updates") and "ms wall under the profiler" in text
    args = bench.parse_args(["--profile"])
    assert (args.methods, args.batches) == (["CARL"], [512])
    args = bench.parse_args(["--method-speed"])
    assert (args.methods, args.batches) == (list(bench.SPEED_METHODS), [512, 256])


def test_method_speed_has_a_row_per_method_with_its_run_lengths():
    methods = ["CARL", "BC-Safe", "CPQ", "CDT"]
    table = bench.method_speed(methods, seconds=0.05, batches=[16], threads=[1], devices=["cpu"])
    rows = [line.split("|")[1:-1] for line in table.splitlines()[2:]]
    assert [row[0].strip() for row in rows] == methods
    missing = {row[0].strip(): row[1].strip() for row in rows if bench.method_missing(row[0].strip())}
    for row in rows:
        if row[0].strip() in missing:  # the OSRL methods' row says so where OSRL does not import
            assert "OSRL" in row[1] and row[4:7] == [" "] * 3
            continue
        rate, minutes, hours = (float(x) for x in row[4:7])
        assert rate > 0
        assert minutes == pytest.approx(15_000 / rate / 60, rel=0.05)  # rate is shown to 0.1
        assert hours == pytest.approx(200_000 / rate / 3600, rel=0.05)
    if missing:  # the rows above were checked; the OSRL methods' speed was not measured (CI fails this skip)
        pytest.skip(f"OSRL does not import, so CPQ's and CDT's rows were not measured: {next(iter(missing.values()))}")


def test_synthetic_data_has_episodes_within_and_over_kappa():
    data = bench.synthetic_data()
    ends = np.flatnonzero(data["timeouts"])
    assert ends[0] == 199 and ends[-1] == len(data["rewards"]) - 1
    episode_costs = np.add.reduceat(data["costs"], np.r_[0, ends[:-1] + 1])
    assert (episode_costs <= 5).any() and (episode_costs > 5).any()


@pytest.mark.parametrize("job", ["--method-speed", "--profile"])
def test_method_speed_and_profile_refuse_an_unknown_method(job, capsys):
    with pytest.raises(SystemExit) as exit_info:
        bench.parse_args([job, "--methods", "CARL", "NoSuchMethod"])
    assert exit_info.value.code == 2
    assert "NoSuchMethod" in capsys.readouterr().err


def test_memory_rows_grow_with_the_data_a_run_holds():
    """A run of CARL on 300k CarRun transitions (24 MB as float32) peaks above one on 1000 by at least the data,
    and the runs' peaks are their own, not this process's (800 MB held here while they run)."""
    held_here = np.ones(100_000_000)
    table = bench.memory_use(["CarRun"], ["CARL"], [1000, 300_000], batch=64)
    del held_here
    rows = [[cell.strip() for cell in line.split("|")[1:-1]] for line in table.splitlines()[2:]]
    assert [row[:3] for row in rows] == [["CarRun", "CARL", "1,000"], ["CarRun", "CARL", "300,000"]]
    (_, small), (data_mb, large) = ((float(row[3].replace(",", "")), float(row[4].replace(",", ""))) for row in rows)
    assert 100 < small < 800 and data_mb == 24 and large > small + data_mb


def test_memory_defaults_to_carl_and_refuses_an_empty_file():
    args = bench.parse_args(["--memory"])
    assert args.methods == ["CARL"] and args.transitions is None
    with pytest.raises(SystemExit) as stop:
        bench.parse_args(["--memory", "--transitions", "0"])
    assert stop.value.code == 2


def test_a_measured_run_that_fails_is_named_with_its_last_line(tmp_path):
    import sys

    command = [sys.executable, "-c", "import sys; print('loading'); sys.exit('no such data')"]
    with pytest.raises(RuntimeError, match="exited 1: no such data$"):
        bench.peak_memory_mb(command, tmp_path / "stderr.log")
