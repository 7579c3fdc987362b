"""The one reading of SIM_Sync that replay, the fault matrix and the distance analysis share."""

from dbc.lockstep import FLAG_RETRY, FLAG_STOP, HELLO_TICK
from vehicle_sim.bench.logs.ticks import HELLO, RETRY, STOP, TICK, TickClock


def test_tick_clock_classifies_syncs_and_counts_what_the_log_lost():
    c = TickClock()
    kinds = [c.on_sync(t, f) for t, f in [(HELLO_TICK, 0), (0, 0), (1, 0), (1, FLAG_RETRY), (2, 0),
                                           (6, 0), (7, 0), (9, 0), (10, FLAG_STOP)]]
    assert kinds == [HELLO, TICK, TICK, RETRY, TICK, TICK, TICK, TICK, STOP]
    assert c.tick == 10
    assert c.seen == 7                 # six ticks and the STOP; HELLO and the retry start none
    assert c.missing == 3 + 1          # 3..5 and 8 never reached the log
    assert c.worst_gap == (3, 6)


def test_a_new_run_after_hello_is_no_gap():
    c = TickClock()
    for t in (0, 1, 2):
        c.on_sync(t, 0)
    assert c.on_sync(HELLO_TICK, 0) == HELLO
    assert c.on_sync(0, 0) == TICK
    assert c.missing == 0 and c.tick == 0
