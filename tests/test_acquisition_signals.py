"""SIGINT and SIGTERM during a session (usacq.acquisition.safety.stop_on_signals)."""

from __future__ import annotations

import os
import signal

import pytest

from usacq.acquisition.safety import stop_on_signals


def test_the_first_ctrl_c_trips_the_stop_and_the_second_raises_at_once():
    # the second Ctrl-C only restored Python's handler: a third was needed to interrupt
    trips = []
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        with stop_on_signals(lambda reason, source: trips.append(source)) as received:
            os.kill(os.getpid(), signal.SIGINT)
            assert trips == ["SIGINT"]
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # the handler runs between two bytecodes: soon
                pass
    assert received == [signal.SIGINT, signal.SIGINT]
    assert signal.getsignal(signal.SIGINT) is before
