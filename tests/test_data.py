"""Loader validation (file, line, column in every message), splits and the sampling period."""

import numpy as np
import pytest

from dynamics.data import (
    COLUMNS,
    DataError,
    estimate_sampling_period,
    load_dagon,
    make_split,
    resolve_path,
)

from .conftest import write_csv

HEADER = ",".join(COLUMNS)
ROW = "0.1,0.0,0.01,1,2,3,0.001,0.002,0.003"


def test_real_file_shape_split_and_period(dagon):
    assert dagon.X.shape == (11567, 6) and dagon.Y.shape == (11567, 3)
    s = make_split("subsampled_sequential", len(dagon))
    assert (len(s.train), len(s.val), len(s.test)) == (6940, 2313, 2314)
    assert np.all(np.diff(s.train) > 0)  # time order kept
    assert len(np.intersect1d(s.train, s.test)) == 0 and len(np.intersect1d(s.val, s.test)) == 0
    assert len(np.union1d(np.union1d(s.train, s.val), s.test)) == 11567
    assert s.test[0] == 1 and s.test[1] == 6  # every 5th row from index 1
    p = estimate_sampling_period(dagon)
    assert p.per_axis["u"] == pytest.approx(0.252, abs=0.002)
    assert p.per_axis["v"] == pytest.approx(0.272, abs=0.002)
    assert p.per_axis["r"] == pytest.approx(0.233, abs=0.002)
    assert p.dt == pytest.approx(0.25, abs=0.01)


def test_first_data_row_is_kept(dagon, dagon_csv):
    first = dagon_csv.read_text().splitlines()[1].split(",")
    assert dagon.X[0, 0] == pytest.approx(float(first[0]))


def test_sequential_split_is_contiguous():
    s = make_split("sequential", 100)
    assert (len(s.train), len(s.val), len(s.test)) == (60, 20, 20)
    assert s.train[-1] + 1 == s.val[0] and s.val[-1] + 1 == s.test[0]


def test_any_column_order_and_extra_columns(tmp_path):
    cols = list(COLUMNS)[::-1] + ["time"]
    vals = ROW.split(",")[::-1] + ["0.25"]
    p = write_csv(tmp_path / "d.csv", ",".join(cols) + "\n" + ",".join(vals) + "\n")
    d = load_dagon(p)
    np.testing.assert_allclose(d.X[0], [0.1, 0.0, 0.01, 1, 2, 3])
    np.testing.assert_allclose(d.Y[0], [0.001, 0.002, 0.003])


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("", "empty file"),
        (HEADER + "\n", "no data rows"),
        (HEADER.replace(",udot", "") + "\n" + ROW + "\n", ":1: missing column udot"),
        (HEADER.replace("vdot", "udot") + "\n" + ROW + "\n", ":1: duplicate column 'udot'"),
        (HEADER + "\n" + ROW + "\n" + ROW.replace("0.01", "abc") + "\n", ":3:3: column 'r': not a number: 'abc'"),
        (HEADER + "\n" + ROW.replace("0.002", "nan") + "\n", ":2:8: column 'vdot': non-finite value 'nan'"),
        (HEADER + "\n" + ROW.replace("1,2,3", "inf,2,3") + "\n", ":2:4: column 'th1': non-finite value 'inf'"),
        (HEADER + "\n" + ROW + ",7\n", ":2: ragged row: 10 fields, the header has 9"),
        (HEADER + "\n\n" + ROW + "\n" + ROW.replace("0.01", "abc") + "\n", ":4:3: column 'r': not a number"),
        (HEADER + "\n" + ROW.replace("0.1,", ",") + "\n", ":2:1: column 'u': not a number: ''"),
    ],
)
def test_malformed_files_name_file_line_and_column(tmp_path, text, fragment):
    p = write_csv(tmp_path / "bad.csv", text)
    with pytest.raises(DataError) as e:
        load_dagon(p)
    msg = str(e.value)
    assert str(p) in msg and fragment in msg
    assert "\n" not in msg


def test_trailing_blank_lines_are_not_rows(tmp_path):
    p = write_csv(tmp_path / "d.csv", HEADER + "\n" + ROW + "\n" + ROW + "\n\n\n")
    assert len(load_dagon(p)) == 2


def test_blank_lines_inside_are_not_rows(tmp_path):
    p = write_csv(tmp_path / "d.csv", "\n" + HEADER + "\n" + ROW + "\n\n  \n" + ROW.replace("0.1,", "0.3,", 1) + "\n")
    d = load_dagon(p)
    assert len(d) == 2 and d.X[1, 0] == 0.3


def test_byte_order_mark_is_accepted(tmp_path):
    p = tmp_path / "bom.csv"
    p.write_bytes(("\ufeff" + HEADER + "\n" + ROW + "\n").encode("utf-8"))
    d = load_dagon(p)
    assert len(d) == 1 and d.X[0, 0] == 0.1


def test_crlf_line_ends_are_accepted(tmp_path):
    p = tmp_path / "crlf.csv"
    p.write_bytes((HEADER + "\r\n" + ROW + "\r\n" + ROW + "\r\n\r\n").encode("utf-8"))
    d = load_dagon(p)
    assert len(d) == 2 and d.Y[1, 2] == float(ROW.split(",")[-1])


def test_excel_style_export_gives_the_same_numbers(tmp_path, dagon_csv):
    """BOM + CRLF + a blank line at the end, as a spreadsheet writes it: the same arrays as the original."""
    text = dagon_csv.read_text().splitlines()[:200]
    p = tmp_path / "excel.csv"
    p.write_bytes(("\ufeff" + "\r\n".join(text) + "\r\n\r\n").encode("utf-8"))
    a, b = load_dagon(p), load_dagon(dagon_csv)
    np.testing.assert_array_equal(a.X, b.X[:199])
    np.testing.assert_array_equal(a.Y, b.Y[:199])


def test_missing_file_and_env_var(tmp_path, monkeypatch):
    with pytest.raises(DataError, match="no such file"):
        load_dagon(tmp_path / "nope.csv")
    monkeypatch.delenv("AUV_DAGON_CSV", raising=False)
    with pytest.raises(DataError, match="AUV_DAGON_CSV"):
        resolve_path(None)
    p = write_csv(tmp_path / "d.csv", HEADER + "\n" + ROW + "\n")
    monkeypatch.setenv("AUV_DAGON_CSV", str(p))
    assert resolve_path(None) == p


def test_binary_file_is_refused(tmp_path):
    p = tmp_path / "bin.csv"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(DataError, match="cannot read"):
        load_dagon(p)
