"""`lbdsil export mcap` on hand-made recordings: the slots' age tables, a cut last record, bad input."""

import json
import struct

import pytest
from mcap.reader import make_reader

from lbdsil.cli import main
from sil.mcap_export import export_mcap
from wire.dialect import load


def _tlog(path, slots: int, cut: int = 0) -> None:
    """Vehicle 1's energy and two sensors' beacons, once per slot, as the world records them."""
    m = load()
    tx = m.MAVLink(None, srcSystem=1, srcComponent=1)
    out = bytearray()
    for k in range(slots):
        ms = 1000 * k
        for msg in (
            m.MAVLink_lbdsil_energy_status_message(ms, 1000.0 - k, 2000.0, 1),
            m.MAVLink_lbdsil_sensor_beacon_message(ms, 0, 10.0, 20.0, float(k), 0, 0),
            m.MAVLink_lbdsil_sensor_beacon_message(ms, 1, -5.0, 7.0, 2.0 * k, 0, 1),
        ):
            out += struct.pack(">Q", 10**6 * k) + msg.pack(tx)
    path.write_bytes(bytes(out[: len(out) - cut]))


def _read(path):
    with open(path, "rb") as f:
        return [(c.topic, json.loads(msg.data)) for _, c, msg in make_reader(f).iter_messages()]


def test_every_slot_becomes_one_age_table_and_a_cut_record_is_left_out(tmp_path):
    _tlog(tmp_path / "session.tlog", slots=5, cut=7)  # the last beacon is cut short
    got = export_mcap(tmp_path, tmp_path / "s.mcap")
    assert not got["tlog_whole"] and got["records"] == 14
    msgs = _read(tmp_path / "s.mcap")
    ages = [d for t, d in msgs if t == "/sensors/ages"]
    assert [a["slot"] for a in ages] == [0, 1, 2, 3, 4]
    assert ages[3]["age_s"] == [3.0, 6.0] and ages[3]["peak_age_s"] == 6.0 and ages[3]["x_m"] == [20.0, 7.0]
    assert ages[4]["sensor_id"] == [0]  # sensor 1's last beacon was the cut record
    batt = [d for t, d in msgs if t == "/uav1/battery"]
    assert [b["fraction"] for b in batt] == [(1000.0 - k) / 2000.0 for k in range(5)]
    assert sum(t == "/mavlink" for t, _ in msgs) == 14


def test_bad_input_is_named(tmp_path, capsys):
    with pytest.raises(ValueError, match="no session.tlog"):
        export_mcap(tmp_path, tmp_path / "s.mcap")
    assert main(["export", "mcap", "-o", str(tmp_path / "s.mcap")]) != 0
    assert "give the session directory" in capsys.readouterr().err
    assert main(["export", "runs/x", str(tmp_path), "-o", str(tmp_path / "s.mcap")]) != 0
    assert "only for 'export mcap" in capsys.readouterr().err
