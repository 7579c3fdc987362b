"""SecOC (dbc.secoc): the MAC, the freshness value, the session handshake, the keys, the layout.

Each test plays both nodes through their real ``SecOC`` objects and the shipped
matrix; the frames are the bytes that would go on the bus."""

from __future__ import annotations

import os
import stat

import pytest

from dbc import DBC_PATH, DbcError
from dbc.bus.keys import keys_for_bus, load_keys, session_pair
from dbc.codec import Codec, default_codec
from dbc.lockstep import read_sync, sync_data
from dbc.secoc import ACCEPT_WINDOW, CONFIRM, REQUEST, RESYNC_QUIET_S, KeyFileError, SecOC, _Cmac

CODEC = default_codec()
PEDALS = CODEC["VEH_Pedals"]
CMD = CODEC["EM_TorqueCmd"]
SYNC = CODEC["SIM_Sync"]


def pedals(plant: SecOC, accel: float = 30.0) -> bytes:
    return plant.sign(PEDALS, PEDALS.encode({"accel_pedal_pct": accel, "brake_pedal_pct": 0.0}))


def test_the_cmac_is_aes_128_cmac_truncated_to_24_bits():
    # RFC 4493, example 2 (a 16-byte message): tag 070a16b4 6b4d4144 f79bdd9d d04a287c
    key = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
    assert _Cmac(key).tag(bytes.fromhex("6bc1bee22e409f96e93d7e117393172a")) == bytes.fromhex("070a16")


def test_the_shipped_matrix_authenticates_what_commands_torque_paces_the_lockstep_or_carries_the_pedals():
    secured = {m.name for m in CODEC.messages if m.secured}
    assert secured == {"SIM_Sync", "EM_Ack", "VEH_Pedals", "ESP_Brake", "EM_TorqueCmd"}
    assert {m.name for m in CODEC.messages if m.handshake} == {"SIM_FvSync", "EM_FvSync"}
    for name in secured:
        m = CODEC[name]
        assert m.length == 8 and not m.protected  # the MAC and the freshness replace CRC and counter


def test_both_sides_verify_what_the_other_signs():
    plant, ecu = session_pair(CODEC)
    assert plant.session == ecu.session is not None
    for _ in range(600):  # past two wraps of the 8-bit freshness byte
        assert ecu.verify(PEDALS, pedals(plant)) is None
        assert plant.verify(CMD, ecu.sign(CMD, CMD.encode({"torque_cmd_rear_nm": 12.0}))) is None
    tick = sync_data(CODEC, 42, 1, plant)
    assert ecu.verify(SYNC, tick) is None and read_sync(CODEC, tick) == (42, 1)


def test_a_frame_sent_again_is_stale_and_so_is_a_recorded_sequence_replayed_later():
    plant, ecu = session_pair(CODEC)
    first = pedals(plant)
    assert ecu.verify(PEDALS, first) is None
    assert ecu.verify(PEDALS, first) == "stale"
    recorded = [pedals(plant, 10.0 + i % 50) for i in range(300)]
    for f in recorded:
        assert ecu.verify(PEDALS, f) is None
    for _ in range(700):
        assert ecu.verify(PEDALS, pedals(plant)) is None
    assert [ecu.verify(PEDALS, f) for f in recorded] == ["stale"] * 300
    assert ecu.verify(PEDALS, pedals(plant)) is None  # the genuine stream goes on
    assert ecu.rejected["VEH_Pedals"] == {"stale": 301}


def test_a_forger_with_the_next_freshness_byte_never_gets_through():
    plant, ecu = session_pair(CODEC)
    real = pedals(plant)
    assert ecu.verify(PEDALS, real) is None
    body = PEDALS.encode({"accel_pedal_pct": 100.0, "brake_pedal_pct": 0.0})[:4]
    nxt = (real[4] + 1) & 0xFF
    forged = [body + bytes((fv,)) + real[5:] for fv in range(256)]      # every freshness byte, the last MAC
    forged += [body + bytes((nxt,)) + os.urandom(3) for _ in range(200)]  # the next one, guessed MACs
    assert {ecu.verify(PEDALS, f) for f in forged} == {"bad_mac"}
    tampered = bytearray(pedals(plant))
    tampered[0] ^= 1
    assert ecu.verify(PEDALS, bytes(tampered)) == "bad_mac"
    assert ecu.verify(PEDALS, pedals(plant)) is None


def test_a_frame_copied_to_another_id_does_not_verify_there():
    plant, _ecu = session_pair(CODEC)
    frame = sync_data(CODEC, 7, 0, plant)
    ack = CODEC["EM_Ack"]
    assert plant.verify(ack, frame) == "bad_mac"  # same layout, another SecOCDataId (and another key)


def test_lost_frames_within_the_window_are_ridden_out_beyond_it_refused():
    plant, ecu = session_pair(CODEC)
    for _ in range(ACCEPT_WINDOW - 1):
        pedals(plant)
    assert ecu.verify(PEDALS, pedals(plant)) is None  # 1023 lost
    for _ in range(ACCEPT_WINDOW + 10):
        pedals(plant)
    assert ecu.verify(PEDALS, pedals(plant)) == "bad_mac"  # 1034 lost: a new session is needed


def test_a_new_session_makes_every_frame_of_the_old_one_worthless():
    plant, ecu = session_pair(CODEC)
    old = [pedals(plant) for _ in range(5)]
    _, req = plant.start()
    ((_, resp),) = ecu.on_sync(req)
    ((_, conf),) = plant.on_sync(resp)
    assert ecu.on_sync(conf) == []
    assert plant.session == ecu.session and ecu.sessions == 2
    assert {ecu.verify(PEDALS, f) for f in old} == {"bad_mac"}
    assert ecu.verify(PEDALS, pedals(plant)) is None


def test_replayed_handshake_frames_change_nothing():
    plant, ecu = session_pair(CODEC)
    _, req = plant.start()
    ((_, resp),) = ecu.on_sync(req)
    ((_, conf),) = plant.on_sync(resp)
    ecu.on_sync(conf)
    session = ecu.session
    assert ecu.verify(PEDALS, pedals(plant)) is None
    # An attacker replays the whole handshake: the request of the session in use is not even
    # answered; the confirm was for an answer of the epoch before; the plant wants no response.
    assert ecu.on_sync(req) == [] and ecu.on_sync(conf) == [] and plant.on_sync(resp) == []
    assert ecu.session == plant.session == session
    assert ecu.verify(PEDALS, pedals(plant)) is None
    assert ecu.sync_rejected == 2 and plant.sync_rejected == 1


def test_forged_handshake_frames_are_refused():
    _plant, ecu = session_pair(CODEC)
    session = ecu.session
    hs = CODEC["SIM_FvSync"]
    for kind in (REQUEST, CONFIRM):
        forged = hs.encode({"fv_kind": kind, "fv_nonce": 12345})[:5] + os.urandom(3)
        assert ecu.on_sync(forged) == []
    assert ecu.on_sync(b"\x01\x02") == []  # a short one
    assert ecu.session == session and ecu.sync_rejected == 3


def test_a_restarted_ecu_asks_for_a_session_and_the_plant_gives_one_only_when_it_hears_nothing():
    plant, ecu = session_pair(CODEC)
    assert ecu.hint(0.0) is None  # a working session: no hint
    fresh = SecOC(CODEC, load_keys(), "ecu")  # the ECU restarted
    assert fresh.verify(PEDALS, pedals(plant)) == "no_session"
    _, hint = fresh.hint(10.0)
    assert fresh.hint(10.05) is None  # not more often than HINT_INTERVAL_S
    plant.verify(CMD, ecu.sign(CMD, CMD.encode({})), now=10.0)  # the old ECU was heard at 10.0 s
    assert plant.on_sync(hint, now=10.0 + RESYNC_QUIET_S / 2) == []  # heard lately: a replayed hint is ignored
    ((_, req),) = plant.on_sync(hint, now=10.0 + RESYNC_QUIET_S)
    ((_, resp),) = fresh.on_sync(req)
    ((_, conf),) = plant.on_sync(resp)
    fresh.on_sync(conf)
    assert fresh.session == plant.session
    assert fresh.verify(PEDALS, pedals(plant)) is None


def test_the_ecu_diagnosis_counts_per_message_and_reason():
    plant, ecu = session_pair(CODEC)
    f = pedals(plant)
    ecu.verify(PEDALS, f)
    ecu.verify(PEDALS, f)
    ecu.verify(SYNC, b"\0" * 8)
    d = ecu.diag_signals()
    assert d["VEH_Pedals_stale"] == 1 and d["SIM_Sync_bad_mac"] == 1 and d["ESP_Brake_bad_mac"] == 0
    em_diag = CODEC["EM_AuthDiag"]
    assert set(d) <= set(em_diag.signal_names)  # every count has its signal in the DBC
    assert em_diag.decode(em_diag.encode(d))["VEH_Pedals_stale"] == 1


# -- keys ----------------------------------------------------------------------------------
def test_the_development_keys_load_and_never_show():
    keys = load_keys()
    assert keys.development and set(keys.keys) >= {"SIM", "VEHICLE", "ESP", "EM"}
    text = repr(keys) + keys.describe()
    assert all(k.hex() not in text for k in keys.keys.values())


def test_the_development_keys_are_refused_on_a_real_bus_without_keys():
    assert keys_for_bus(None, {"interface": "virtual", "channel": "x"}).development
    assert keys_for_bus(None, {"interface": "socketcan", "channel": "vcan0"}).development
    assert keys_for_bus(None, {"interface": "udp_multicast", "channel": "239.0.0.1"}).development
    with pytest.raises(KeyFileError, match="not a virtual bus: give the SecOC keys with --keys FILE"):
        keys_for_bus(None, {"interface": "socketcan", "channel": "can0"})
    with pytest.raises(KeyFileError, match="--keys"):
        keys_for_bus(None, {"interface": "pcan", "channel": "PCAN_USBBUS1"})


SECRET = "00112233445566778899aabbccddeeff"


@pytest.mark.parametrize("text, why", [
    ("", r"expected a \[keys\] table"),
    ("[keys]\nEM = 1\n", "key EM: must be 32 hex digits"),
    ("[keys]\nEM = \"0011\"\n", "key EM: must be 32 hex digits"),
    (f"[keys]\nEM = \"{SECRET[:-1]}z\"\n", "key EM: must be 32 hex digits"),
    (f"develop = true\n[keys]\nEM = \"{SECRET}\"\n", "unknown key develop"),
    (f"development = 1\n[keys]\nEM = \"{SECRET}\"\n", "development must be true or false"),
    ("[keys\n", "not valid TOML"),
    ("".join('[keys]\n' if i == 0 else f'K{i} = "{SECRET}"\n' for i in range(70)), "more than 64"),
])
def test_a_bad_key_file_is_one_line_without_a_key_in_it(tmp_path, text, why):
    p = tmp_path / "k.toml"
    p.write_text(text)
    p.chmod(0o600)
    with pytest.raises(KeyFileError, match=why) as e:
        load_keys(p)
    assert "\n" not in str(e.value) and SECRET not in str(e.value) and SECRET[:-1] not in str(e.value)


def test_key_files_that_are_not_files_are_refused(tmp_path):
    for p, why in ((tmp_path / "none.toml", "cannot read key file"), (tmp_path, "not a regular file")):
        with pytest.raises(KeyFileError, match=why):
            load_keys(p)
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (70 << 10))
    big.chmod(0o600)
    with pytest.raises(KeyFileError, match="larger than"):
        load_keys(big)
    if os.path.exists("/dev/zero"):
        with pytest.raises(KeyFileError, match="not a regular file"):
            load_keys("/dev/zero")


def test_a_key_file_without_a_node_the_matrix_needs_is_refused(tmp_path):
    p = tmp_path / "k.toml"
    p.write_text(f'[keys]\nEM = "{SECRET}"\n')
    p.chmod(0o600)
    with pytest.raises(KeyFileError, match="no key for ESP, SIM, VEHICLE"):
        SecOC(CODEC, load_keys(p), "plant")


def test_opener_keys_new_writes_a_private_file_and_never_overwrites(tmp_path, capsys):
    from vehicle_sim.commands import main as opener

    p = tmp_path / "mine.toml"
    assert opener(["keys", "new", str(p)]) == 0
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    keys = load_keys(p)
    assert not keys.development and set(keys.keys) == {"SIM", "VEHICLE", "ESP", "EM", "XCP"}   # XCP: seed & key
    before = p.read_bytes()
    assert opener(["keys", "new", str(p)]) == 2 and p.read_bytes() == before
    assert "never overwritten" in capsys.readouterr().err
    plant, ecu = session_pair(CODEC, keys)
    dev_plant, _ = session_pair(CODEC)
    assert ecu.verify(PEDALS, pedals(plant)) is None
    assert ecu.verify(PEDALS, pedals(dev_plant)) == "bad_mac"  # another key set: nothing verifies


# -- the layout, as the codec checks it ----------------------------------------------------
BASE = DBC_PATH.read_text()


def _codec(text: str) -> Codec:
    from dbc import load_database

    p = _codec.tmp / "m.dbc"
    p.write_text(text)
    return Codec(load_database(p))


@pytest.mark.parametrize("old, new, why", [
    (' SG_ secoc_fv : 32|8@1+ (1,0) [0|255] "" EM\n SG_ secoc_mac : 40|24@1+ (1,0) [0|16777215] "" EM\n\nBO_ 272',
     ' SG_ secoc_mac : 40|24@1+ (1,0) [0|16777215] "" EM\n\nBO_ 272', "secoc_fv is missing"),
    ('BA_ "SecOCDataId" BO_ 256 8448;', "", "no SecOCDataId"),
    ('BA_ "SecOCDataId" BO_ 256 8448;', 'BA_ "SecOCDataId" BO_ 256 8704;', "the same SecOCDataId 8704"),
    ('BA_ "SecOCDataId" BO_ 256 8448;', 'BA_ "SecOCDataId" BO_ 256 99999;', "not a 16-bit data id"),
    (" SG_ brake_pedal_pct : 12|12@1+", " SG_ brake_pedal_pct : 23|12@0+", "in the 4 authentic bytes"),
    (' SG_ secoc_mac : 40|24@1+ (1,0) [0|16777215] "" EM\n\nBO_ 272',
     ' SG_ secoc_mac : 40|16@1+ (1,0) [0|16777215] "" EM\n\nBO_ 272', "secoc_mac must be the raw unsigned"),
    ('BA_ "GenMsgCycleTime" BO_ 530 1000;', 'BA_ "GenMsgCycleTime" BO_ 530 1000;\nBA_ "SecOCDataId" BO_ 530 77;',
     "SecOCDataId 77 but no secoc_fv/secoc_mac"),
])
def test_a_secured_layout_that_does_not_hold_together_is_refused(tmp_path, old, new, why):
    assert old in BASE, old
    _codec.tmp = tmp_path
    with pytest.raises(DbcError, match=why):
        _codec(BASE.replace(old, new, 1))
