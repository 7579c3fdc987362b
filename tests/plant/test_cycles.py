"""Driving cycles: the regulation's NEDC, FTP-75, shipped traces, user files and their validation."""

import numpy as np
import pytest

from vehicle_sim.driving.cycles import BUILTIN, CycleError, ftp75, get_cycle, load_cycle_file, nedc


def test_nedc_from_the_regulation():
    c = nedc()
    assert c.duration_s == 1180.0
    # 4 x ECE-15 (1018 m each from the table's speeds) + EUDC (6955 m)
    assert c.distance_km == pytest.approx(4 * 1.01833 + 6.95486, abs=1e-4)
    assert c.max_speed_kmh == 120.0
    v = dict(zip(c.time_s, c.speed_kmh))
    assert v[15.0] == 15.0 and v[61.0] == 32.0 and v[143.0] == 50.0        # ECE-15 plateaus
    assert v[195 + 61.0] == 32.0                                           # second ECE-15
    assert v[780 + 61.0] == 70.0 and v[780 + 336.0] == 120.0               # EUDC


def test_ftp75_is_udds_soak_and_hot_start():
    c, u = ftp75(), get_cycle("udds")
    assert u.duration_s == 1369.0 and u.distance_km == pytest.approx(11.99, abs=0.01)
    assert c.duration_s == 1369.0 + 600.0 + 505.0
    assert c.distance_km == pytest.approx(17.77, abs=0.01)
    t, v = c.time_s, c.speed_kmh
    tr, vr, _ = c.resample(0.01)
    soak = (tr > 1369.0) & (tr < 1969.0)
    assert soak.sum() > 59000 and np.all(vr[soak] == 0.0)  # parked through the soak
    np.testing.assert_array_equal(v[t >= 1969.0], u.speed_kmh[u.time_s <= 505.0])


@pytest.mark.parametrize("name", BUILTIN)
def test_shipped_cycles_load_with_source(name):
    c = get_cycle(name)
    assert c.duration_s > 500 and c.distance_km > 4
    assert c.source
    assert np.all(np.diff(c.time_s) > 0) and np.all(c.speed_kmh >= 0)


def test_stand_ins_have_grade_and_close_their_altitude():
    for name, avl in (("urban", "AVL Urban"), ("extraurban", "AVL Extraurban"), ("highway", "AVL Highway")):
        c = get_cycle(name)
        assert c.stand_in_for == avl
        assert np.abs(c.grade_pct).max() > 2.0
        # altitude = ∫ grade ds returns to the start (no net climb that would bias ΔSOC)
        ds = np.diff(c.time_s) * (c.speed_kmh[1:] + c.speed_kmh[:-1]) / 2 / 3.6
        climb = np.sum(ds * (c.grade_pct[1:] + c.grade_pct[:-1]) / 2 / 100)
        assert abs(climb) < 2.0


def test_resample_to_10ms():
    c = nedc()
    t, v, _g = c.resample(0.01)
    assert t[1] - t[0] == pytest.approx(0.01) and len(t) == 118001
    assert v[1150] == pytest.approx(15 * (11.5 - 11) / 4 / 3.6)  # on the first ramp, 0 -> 15 km/h over 11-15 s


def test_truncated():
    c = get_cycle("ftp75").truncated(300)
    assert c.duration_s == pytest.approx(300.0)


def test_unknown_cycle():
    with pytest.raises(CycleError, match="unknown cycle 'nope'"):
        get_cycle("nope")


def test_user_cycle_with_grade(tmp_path):
    f = tmp_path / "mine.csv"
    f.write_text("# my commute\ntime_s,speed_kmh,grade_pct\n0,0,0\n1,3.6,1.5\n5,18,2\n10,0,0\n")
    c = load_cycle_file(f)
    assert c.name == "mine" and c.duration_s == 10 and c.grade_pct[1] == 1.5


BAD = [
    ("time_s,velocity\n0,0\n1,1\n", "line 1: header must name time_s and speed_kmh"),
    ("time_s,speed_kmh,slope\n0,0,0\n1,1,0\n", "line 1: unknown column 'slope'"),
    ("time_s,speed_kmh\n0,0\n1,abc\n2,0\n", "line 3: speed_kmh is not a number: 'abc'"),
    ("time_s,speed_kmh\n0,0\n1,\n2,0\n", "line 3: missing speed_kmh"),
    ("time_s,speed_kmh\n0,0\n1,5\n2,-1\n", "line 4: negative speed -1 km/h"),
    ("time_s,speed_kmh\n0,0\n2,5\n2,6\n", "line 4: time not increasing (2 s then 2 s)"),
    ("time_s,speed_kmh\n0,0\n1,50\n", "line 3: acceleration 13.89 m/s² above 6 m/s²"),
    ("time_s,speed_kmh\n0,100\n1,50\n", "line 3: deceleration 13.89 m/s² above 9.5 m/s²"),
    ("time_s,speed_kmh\n0,0\n1,1,7\n", "line 3: expected 2 values, got 3"),
    ("time_s,speed_kmh,grade_pct\n0,0,0\n1,1,45\n", "line 3: grade 45 % beyond ±30 %"),
    ("time_s,speed_kmh\n0,0\n1,nan\n", "line 3: speed_kmh is not finite: 'nan'"),
    ("time_s,speed_kmh\n-1,0\n1,0\n", "line 2: time_s must start at >= 0"),
    ("time_s,speed_kmh\n0,0\n", "needs at least two data rows"),
    ("", "empty cycle file"),
]


@pytest.mark.parametrize("text, message", BAD)
def test_bad_cycle_files_name_file_line_and_problem(tmp_path, text, message):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(CycleError) as exc:
        load_cycle_file(f)
    msg = str(exc.value)
    assert str(f) in msg and message in msg and "\n" not in msg


def test_missing_and_binary_cycle_files(tmp_path):
    with pytest.raises(CycleError, match="no such cycle file"):
        load_cycle_file(tmp_path / "none.csv")
    b = tmp_path / "bin.csv"
    b.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(CycleError, match="cannot read cycle file"):
        load_cycle_file(b)
