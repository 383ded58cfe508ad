"""``--format mcap``: the time series of ``auv track``, ``auv estimate`` and ``auv simulate`` as ROS 2 bags
(MCAP storage), read back with rosbags' AnyReader and compared with the CSV beside them."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dynamics.data import load_csv, read_metadata
from dynamics.io import atomic_write_csv, read_csv_columns
from dynamics.rosio import BagError, simulate_topics, stamp_origin, write_bag
from experiments.cli import main

from .bags import read_messages

DT = 0.2524  # the Dagon's period, s (dynamics/plant/dagon_params.toml)


def read_bag(path: Path) -> dict[str, tuple[str, list[int], list]]:
    """topic -> (message type, bag stamps [ns], messages)."""
    assert (path / "metadata.yaml").is_file() and len(list(path.glob("*.mcap"))) == 1
    return read_messages(path)


def stamps_of(t: np.ndarray) -> list[int]:
    return [int(x) for x in np.round(np.asarray(t) * 1e9)]


def at_the_period(stamps: list[int], rows: int) -> None:
    """``rows`` stamps from 0, one period apart (to the nanosecond of rounding)."""
    assert len(stamps) == rows and stamps[0] == 0
    assert np.all(np.abs(np.diff(stamps) - DT * 1e9) <= 1)


def header_ns(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def check_twist(bag, topic: str, t, u, v, r, msgtype="geometry_msgs/msg/TwistStamped"):
    """Every row with a finite value is a message, stamped with its time, carrying (u, v, r) in ROS's
    base_link (x forward, y left, z up): (u, -v, -r)."""
    typ, stamps, msgs = bag[topic]
    assert typ == msgtype, topic
    keep = ~(np.isnan(u) & np.isnan(v) & np.isnan(r))
    assert stamps == stamps_of(t[keep]), topic
    assert [header_ns(m) for m in msgs] == stamps and all(m.header.frame_id == "base_link" for m in msgs)
    tw = [m.twist.twist if msgtype.endswith("WithCovarianceStamped") else m.twist for m in msgs]
    got = np.array([[w.linear.x, w.linear.y, w.angular.z] for w in tw])
    np.testing.assert_allclose(got, np.stack([u, -v, -r], 1)[keep], rtol=1e-12, atol=0, equal_nan=True)
    return msgs


def no_rate(u, v) -> np.ndarray:
    """A DVL's angular fields: 0 where it measured, NaN (no message) where it did not."""
    return np.where(np.isnan(u) & np.isnan(v), np.nan, 0.0)


def check_floats(bag, topic: str, t, x):
    typ, stamps, msgs = bag[topic]
    assert typ == "std_msgs/msg/Float64", topic
    keep = np.isfinite(x)
    assert stamps == stamps_of(t[keep]), topic
    np.testing.assert_allclose([m.data for m in msgs], x[keep], rtol=1e-12, atol=0)


def check_imu(bag, topic: str, t, r) -> None:
    """The gyro's r as angular_velocity.z, about z up (-r); no orientation and no acceleration (element 0 of their
    covariances at -1, the message's convention), the rate's covariance not known (all 0)."""
    typ, stamps, imu = bag[topic]
    keep = np.isfinite(r)
    assert typ == "sensor_msgs/msg/Imu" and stamps == stamps_of(t[keep]) == [header_ns(m) for m in imu]
    np.testing.assert_allclose([m.angular_velocity.z for m in imu], -r[keep], rtol=1e-12, atol=0)
    for m in imu:
        assert m.orientation_covariance[0] == -1 and m.linear_acceleration_covariance[0] == -1
        assert np.all(m.angular_velocity_covariance == 0) and m.orientation.w == 1


def check_covariance(msgs, std: np.ndarray) -> None:
    cov = np.array([m.twist.covariance for m in msgs]).reshape(-1, 6, 6)
    np.testing.assert_allclose(cov[:, [0, 1, 5], [0, 1, 5]], std**2, rtol=1e-12, atol=0)
    off = cov.copy()
    off[:, [0, 1, 5], [0, 1, 5]] = 0
    assert np.all(off == 0)


def check_array(bag, topic: str, t, cols, names: tuple[str, ...]) -> None:
    typ, stamps, msgs = bag[topic]
    assert typ == "std_msgs/msg/Float64MultiArray"
    assert stamps == stamps_of(t)
    for m in msgs:
        (dim,) = m.layout.dim
        assert (dim.label, dim.size, dim.stride) == (",".join(names), len(names), len(names))
    np.testing.assert_allclose(np.array([m.data for m in msgs]), np.stack([cols[c] for c in names], 1), rtol=1e-12)


def test_track_writes_its_time_series_as_a_bag(tmp_path, capsys):
    out = tmp_path / "t"
    # a 20-point buffer: the learner's first fit after 20 points (about 6 s), a point offered per step after it
    argv = ["track", "--duration", "20", "--warmup", "5", "--buffer", "20", "--no-progress", "--format", "MCAP"]
    argv += ["--out", str(out)]
    assert main(argv) == 0
    assert "timeseries/ (MCAP)" in capsys.readouterr().out
    c = read_csv_columns(out / "timeseries.csv")
    with open(out / "timeseries.csv", newline="") as f:
        status = [row["status"] for row in csv.DictReader(f)]
    t = c["t"]
    rows = round(20 / DT)
    bag = read_bag(out / "timeseries")
    assert set(bag) == {
        "/reference/twist",
        "/truth/twist",
        "/estimate/twist",
        "/model/prediction/twist",
        "/model/uncertainty",
        "/thrusters/command",
        "/learner/uncertainty",
        "/learner/stored",
        "/learner/retrained",
        "/learner/prior_weight",  # the default prior (auto) weighs its file's thruster map
        "/learner/thruster_health",  # and estimates its thrusters' healths
        "/controller/solve_ms",
        "/controller/status",
        "/estimator/estimate_ms",
    }
    check_twist(bag, "/reference/twist", t, c["ref_u"], c["ref_v"], c["ref_r"])
    truth = check_twist(bag, "/truth/twist", t, c["u"], c["v"], c["r"])
    assert len(truth) == rows
    at_the_period(bag["/truth/twist"][1], rows)
    est = check_twist(
        bag, "/estimate/twist", t, c["est_u"], c["est_v"], c["est_r"], "geometry_msgs/msg/TwistWithCovarianceStamped"
    )
    check_covariance(est, np.stack([c["std_u"], c["std_v"], c["std_r"]], 1))
    pred = check_twist(bag, "/model/prediction/twist", t, c["pred_u"], c["pred_v"], c["pred_r"])
    assert len(pred) > 60  # the linear MPC predicts at (nearly) every step
    check_array(bag, "/thrusters/command", t, c, ("n1", "n2", "n3"))
    check_array(bag, "/learner/prior_weight", t, c, ("prior_weight_u", "prior_weight_v", "prior_weight_r"))
    for topic, col in [
        ("/model/uncertainty", "unc"),
        ("/learner/uncertainty", "uncertainty_in"),
        ("/learner/stored", "stored"),
        ("/learner/retrained", "retrained"),
        ("/controller/solve_ms", "solve_ms"),
        ("/estimator/estimate_ms", "estimate_ms"),
    ]:
        check_floats(bag, topic, t, c[col])
    stored = [m.data for m in bag["/learner/stored"][2]]
    assert len(stored) >= rows // 2 and set(stored) <= {0.0, 1.0} and sum(stored) >= 10
    typ, stamps, msgs = bag["/controller/status"]
    assert typ == "std_msgs/msg/String" and stamps == stamps_of(t) and [m.data for m in msgs] == status


def test_estimate_writes_a_bag_per_seed_and_for_a_kept_seed(tmp_path, capsys):
    out = tmp_path / "e"
    argv = [
        "estimate",
        "--source",
        "sim",
        "--duration",
        "40",
        "--calibration",
        "40",
        "--dvl-dropout",
        "20:5",
        "--estimator",
        "ukf-learned-q,random-walk",
        "--seed",
        "0,1",
        "--no-progress",
        "--format",
        "mcap",
        "--out",
        str(out),
    ]
    assert main(argv) == 0

    def check(folder: Path) -> None:
        c = read_csv_columns(folder / "timeseries.csv")
        t = c["t"]
        bag = read_bag(folder / "timeseries")
        names = {"ukf-learned-q": "ukf_learned_q", "random-walk": "random_walk"}
        expected = {"/truth/twist", "/dvl/twist", "/imu/data", "/measurement/dvl_dropout", "/thrusters/input"}
        for topic in names.values():
            expected |= {f"/estimate/{topic}/twist", f"/estimate/{topic}/nees", f"/estimate/{topic}/nis"}
        if "prior_weight_u" in c:  # a model that weighs its prior (--model auto) publishes its weights
            expected.add("/learner/prior_weight")
        assert set(bag) == expected
        check_twist(bag, "/truth/twist", t, c["true_u"], c["true_v"], c["true_r"])
        # the DVL's u, v and the gyro's r apart, as a vehicle records them: the DVL's dropout (20-25 s) is a gap
        dvl = check_twist(bag, "/dvl/twist", t, c["z_u"], c["z_v"], no_rate(c["z_u"], c["z_v"]))
        assert not [m for m in dvl if 20.0 <= header_ns(m) / 1e9 < 25.0]
        assert len(t) - len(dvl) >= 18
        check_imu(bag, "/imu/data", t, c["z_r"])
        check_floats(bag, "/measurement/dvl_dropout", t, c["dropout"])
        assert sum(m.data for m in bag["/measurement/dvl_dropout"][2]) >= 18
        check_array(bag, "/thrusters/input", t, c, ("n1", "n2", "n3"))
        for name, topic in names.items():
            est = check_twist(
                bag,
                f"/estimate/{topic}/twist",
                t,
                *(c[f"{name}:{a}"] for a in "uvr"),
                msgtype="geometry_msgs/msg/TwistWithCovarianceStamped",
            )
            assert len(est) == len(t) == round(40 / DT) + 1
            check_covariance(est, np.stack([c[f"{name}:std_{a}"] for a in "uvr"], 1))
            check_floats(bag, f"/estimate/{topic}/nees", t, c[f"{name}:nees"])
            check_floats(bag, f"/estimate/{topic}/nis", t, c[f"{name}:nis"])
        at_the_period(bag["/truth/twist"][1], len(t))

    for seed in (0, 1):
        check(out / f"seed{seed}")
    # a finished seed is kept; one without its bag gets it from its timeseries.csv
    shutil.rmtree(out / "seed1" / "timeseries")
    capsys.readouterr()
    assert main(argv) == 0
    assert capsys.readouterr().err.count("finished earlier") == 2
    check(out / "seed1")


LOG_COLUMNS = ("t", "u", "v", "r", "th1", "th2", "th3", "udot", "vdot", "rdot", "u_true", "v_true", "r_true")


def test_simulate_writes_what_the_vehicle_records(tmp_path, capsys):
    log = tmp_path / "run" / "log.csv"
    assert main(["simulate", "--duration", "30", "--seed", "3", "--format", "mcap", "--out", str(log)]) == 0
    assert f"{tmp_path / 'run' / 'log'}/ (MCAP)" in capsys.readouterr().out
    assert read_metadata(log) == {"thrusters": "speeds", "t0": "0.0"}  # the preamble: speeds, from the epoch
    c = load_csv(log, LOG_COLUMNS)
    t = c["t"]
    bag = read_bag(tmp_path / "run" / "log")
    assert set(bag) == {"/dvl/twist", "/imu/data", "/thrusters/speed"}
    check_twist(bag, "/dvl/twist", t, c["u"], c["v"], no_rate(c["u"], c["v"]))  # a DVL: u, v; angular 0
    check_imu(bag, "/imu/data", t, c["r"])
    at_the_period(bag["/imu/data"][1], round(30 / DT) + 1)
    check_array(bag, "/thrusters/speed", t, c, ("th1", "th2", "th3"))
    # written again: the bag is replaced, no temporary folder is left
    assert main(["simulate", "--duration", "10", "--seed", "3", "--format", "mcap", "--out", str(log)]) == 0
    assert len(read_bag(tmp_path / "run" / "log")["/imu/data"][2]) == round(10 / DT) + 1
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["log", "log.csv"]


def test_the_thrusters_and_gaps_come_from_the_columns(tmp_path):
    t = 0.25 * np.arange(6)
    u = np.array([0.1, np.nan, 0.3, 0.4, 0.5, 0.6])
    v = np.array([0.0, np.nan, np.nan, 0.1, 0.2, 0.3])
    cols = {"t": t, "u": u, "v": v, "r": 0.01 * t, **{f"th{j}": j * t for j in range(1, 6)}}
    bag = read_bag(write_bag(tmp_path / "b", cols, simulate_topics(cols)))
    _, stamps, dvl = bag["/dvl/twist"]
    assert stamps == stamps_of(t[[0, 2, 3, 4, 5]])  # the row with neither u nor v: no message
    assert dvl[1].twist.linear.x == 0.3 and np.isnan(dvl[1].twist.linear.y)  # half a row: NaN kept
    check_array(bag, "/thrusters/speed", t, cols, ("th1", "th2", "th3", "th4", "th5"))
    with pytest.raises(BagError, match="expected th1..th2"):
        simulate_topics({"t": t, "th1": t, "th3": t})
    with pytest.raises(BagError, match="'t' must be finite, non-negative and increasing"):
        write_bag(tmp_path / "c", {**cols, "t": t[::-1].copy()}, simulate_topics(cols))
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["simulate", "--format", "parquet"], "auv simulate: error: --format: unknown name 'parquet'"),
        (["track", "--format", "bag"], "auv track: error: --format: unknown name 'bag'"),
        (["estimate", "--format", "ros"], "auv estimate: error: --format: unknown name 'ros'"),
    ],
)
def test_a_bad_format_is_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"{message} (known: csv, mcap)"


def test_a_folder_in_the_bags_place_is_refused_before_the_run(tmp_path, capsys):
    (tmp_path / "log").mkdir()
    (tmp_path / "log" / "notes.txt").write_text("mine\n")
    argv = ["simulate", "--duration", "5", "--format", "mcap", "--out", str(tmp_path / "log.csv")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists and is not a ROS 2 bag; not overwriting it" in err
    assert not (tmp_path / "log.csv").exists() and (tmp_path / "log" / "notes.txt").is_file()


T0 = 1_750_000_123.25  # an ingested log's clock at its t = 0 (seconds since the epoch)


def test_runs_on_a_log_keep_its_time_base(tmp_path, capsys):
    """A log with a ``t0`` preamble whose rows start 2.5 s after it (as an ingested one may): the bags of
    ``auv estimate --source log`` and ``auv track --reference log`` are stamped from the recording's clock
    at the first row they use (the estimate's first, t0 + 2.5 s; the track reference's seeded row), not
    from the epoch; the estimate's CSV keeps t from 0 and gives the
    recording's clock in its stamp column. ``auv simulate --start-time`` writes such a log."""
    sim = tmp_path / "sim.csv"
    assert main(["simulate", "--duration", "60", "--seed", "2", "--start-time", str(T0), "--out", str(sim)]) == 0
    assert float(read_metadata(sim)["t0"]) == T0
    cols = load_csv(sim, LOG_COLUMNS)
    log = tmp_path / "ingested.csv"
    atomic_write_csv(log, {**cols, "t": cols["t"] + 2.5}, metadata={"thrusters": "speeds", "t0": repr(T0)})
    first = stamp_origin(T0 + 2.5)
    assert first == 1_750_000_125_750_000_000

    est = tmp_path / "est"
    argv = ["estimate", "--source", "log", "--data", str(log), "--duration", "40", "--calibration", "40"]
    argv += ["--estimator", "random-walk", "--no-progress", "--format", "mcap", "--out", str(est)]
    assert main(argv) == 0
    c = read_csv_columns(est / "timeseries.csv")
    assert c["t"][0] == 0.0
    np.testing.assert_allclose(c["stamp"], T0 + 2.5 + c["t"], rtol=0, atol=1e-6)
    bag = read_bag(est / "timeseries")
    for topic in ("/truth/twist", "/imu/data", "/estimate/random_walk/twist"):
        _, stamps, msgs = bag[topic]
        assert stamps[0] == first and header_ns(msgs[0]) == first, topic
        assert np.all(np.abs(np.diff(stamps) - DT * 1e9) <= 1), topic
    # a kept run's bag, rebuilt from its timeseries.csv, keeps the time base (to the CSV's microseconds)
    shutil.rmtree(est / "timeseries")
    assert main(argv) == 0
    assert abs(read_bag(est / "timeseries")["/truth/twist"][1][0] - first) < 1000

    # across a gap in the log (an ingested DVL dropout) the stamps keep the recording's clock
    gap = tmp_path / "gap.csv"
    t_gap = cols["t"] + 2.5 + 20.0 * (np.arange(len(cols["t"])) >= 100)
    atomic_write_csv(gap, {**cols, "t": t_gap}, metadata={"thrusters": "speeds", "t0": repr(T0)})
    argv_gap = [*argv[:4], str(gap), *argv[5:-1], str(tmp_path / "est-gap")]
    assert main(argv_gap) == 0
    c = read_csv_columns(tmp_path / "est-gap" / "timeseries.csv")
    np.testing.assert_allclose(c["stamp"], T0 + t_gap[: len(c["t"])], rtol=0, atol=1e-6)
    _, stamps, _ = read_bag(tmp_path / "est-gap" / "timeseries")["/truth/twist"]
    assert (stamps[100] - stamps[99]) / 1e9 == pytest.approx(20.0 + DT, abs=1e-6)

    trk = tmp_path / "trk"
    argv = ["track", "--reference", "log", "--data", str(log), "--duration", "10", "--warmup", "5"]
    assert main([*argv, "--buffer", "20", "--no-progress", "--format", "mcap", "--out", str(trk)]) == 0
    bag = read_bag(trk / "timeseries")
    # the reference is the log's window from a seeded row: the run's t = 0 is that row's clock
    row = json.loads((trk / "summary.json").read_text())["reference_start_row"]
    assert row > 0
    start = stamp_origin(T0 + float(cols["t"][row]) + 2.5)
    for topic in ("/truth/twist", "/reference/twist", "/thrusters/command"):
        _, stamps, msgs = bag[topic]
        assert stamps[0] == start, topic
    assert header_ns(bag["/truth/twist"][2][0]) == start
    capsys.readouterr()


def test_a_bag_is_stamped_from_its_clock(tmp_path):
    """``write_bag``'s ``t0``: the stamps are t0 + t to the nanosecond (its whole seconds and its fraction
    apart, not one float); a clock before the epoch or not finite is refused."""
    t = 0.25 * np.arange(4)
    cols = {"t": t, "u": t, "v": t, "r": t, "th1": t}
    bag = read_bag(write_bag(tmp_path / "b", cols, simulate_topics(cols, "commands"), t0=1_750_000_000.123456789))
    assert set(bag) == {"/dvl/twist", "/imu/data", "/thrusters/command"}
    _, stamps, msgs = bag["/imu/data"]
    assert stamps == [1_750_000_000_123_456_717 + 250_000_000 * k for k in range(4)]  # the float's own digits
    assert [header_ns(m) for m in msgs] == stamps
    for bad in (-1.0, float("nan")):
        with pytest.raises(BagError, match="t0 must be finite and non-negative"):
            write_bag(tmp_path / "c", cols, simulate_topics(cols), t0=bad)
    with pytest.raises(BagError, match="expected speeds or commands"):
        simulate_topics(cols, "pwm")


@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_result_files_follow_the_umask(tmp_path, umask):
    """CSV, JSON, TOML and PNG results and the bag are created as the umask says (mkstemp's 0600 had hidden
    them from the group)."""
    import os

    old = os.umask(umask)
    try:
        out = tmp_path / "t"
        argv = ["track", "--controller", "pid", "--estimator", "raw", "--duration", "5", "--warmup", "1"]
        assert main([*argv, "--format", "mcap", "--no-progress", "--out", str(out)]) == 0
    finally:
        os.umask(old)
    files = [p for p in out.rglob("*") if p.is_file()]
    kinds = {p.suffix for p in files}
    assert {".csv", ".json", ".toml", ".png", ".mcap"} <= kinds, kinds
    for p in files:
        assert p.stat().st_mode & 0o777 == 0o666 & ~umask, (p.name, oct(p.stat().st_mode))
