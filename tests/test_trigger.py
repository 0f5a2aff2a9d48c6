"""Trigger board: framing, scripted byte transcripts over a real pty, emulator faults."""
from __future__ import annotations

import os
import threading
import time
import tty

import pytest

from acr.drivers.errors import CommunicationError, DeviceFault, FirmwareVersionError
from acr.drivers.trigger import TriggerBoard
from acr.firmware_protocols.trigger import framing as fr
from acr.firmware_protocols.trigger.emulator import TriggerBoardEmulator, TriggerFault
from acr.firmware_protocols.trigger.framing import Command, NakCode


# -- framing ------------------------------------------------------------------------------
def test_crc_is_ccitt_false_check_value():
    assert fr.crc16_ccitt_false(b"123456789") == 0x29B1


def test_worked_example_of_protocol_md():
    assert fr.encode(7, Command.TRIGGER, fr.TRIGGER_REQ_PAYLOAD.pack(1000)).hex(" ") == "a5 04 07 02 e8 03 00 00 e4 b3"
    reply = fr.encode(7, Command.TRIGGERED, fr.TRIGGERED_PAYLOAD.pack(3, 12_345_678))
    assert reply.hex(" ") == "a5 0c 07 82 03 00 00 00 4e 61 bc 00 00 00 00 00 2b 3e"


def test_parser_resyncs_after_garbage_and_bad_crc():
    good = fr.encode(9, Command.VERSION, fr.VERSION_PAYLOAD.pack(1, 2, 3))
    corrupt = bytearray(good)
    corrupt[-1] ^= 0x01
    p = fr.FrameParser()
    stream = b"\x00\x13" + bytes(corrupt) + b"\xa5\xff" + good
    packets = []
    for b in stream:                         # byte by byte: the worst case for a stream parser
        packets += p.feed(bytes([b]))
    assert packets == [fr.Packet(9, Command.VERSION, fr.VERSION_PAYLOAD.pack(1, 2, 3))]
    assert p.crc_errors == 1
    assert p.length_errors == 1


def test_parser_resync_abandons_spurious_sof():
    good = fr.encode(1, Command.VERSION, fr.VERSION_PAYLOAD.pack(1, 2, 3))
    p = fr.FrameParser()
    assert p.feed(b"\xa5\x20" + good) == []       # LEN 32 candidate swallows the real frame
    assert p.resync() == [fr.Packet(1, Command.VERSION, fr.VERSION_PAYLOAD.pack(1, 2, 3))]


# -- scripted transcripts over a pty ------------------------------------------------------
class ScriptedPeer:
    """Plays the board from a script: for each step read len(expected) bytes, reply."""

    def __init__(self, script: list[tuple[bytes, bytes]]) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.script = script
        self.received: list[bytes] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        for expected, reply in self.script:
            got = b""
            while len(got) < len(expected):
                got += os.read(self.master, len(expected) - len(got))
            self.received.append(got)
            if reply:
                os.write(self.master, reply)

    def close(self) -> None:
        self.thread.join(timeout=2)
        os.close(self.master)
        os.close(self.slave)


PING1 = bytes.fromhex("a5 00 01 01 ef 8c")
VERSION1 = bytes.fromhex("a5 04 01 81 01 02 9c 01 a8 5a")


def test_transcript_connect_and_trigger():
    trig2 = fr.encode(2, Command.TRIGGER, fr.TRIGGER_REQ_PAYLOAD.pack(1000))
    reply2 = fr.encode(2, Command.TRIGGERED, fr.TRIGGERED_PAYLOAD.pack(3, 12_345_678))
    peer = ScriptedPeer([(PING1, VERSION1), (trig2, reply2)])
    with TriggerBoard(peer.port) as board:
        assert (board.version.protocol_major, board.version.protocol_minor, board.version.firmware_build) == (1, 2, 412)
        r = board.trigger(1000)
    peer.close()
    assert peer.received == [PING1, trig2]
    assert r.count == 3 and r.board_time_s == pytest.approx(12.345678)


def test_transcript_stale_reply_dropped_and_corrupt_reply_retried_with_same_seq():
    trig2 = fr.encode(2, Command.TRIGGER, fr.TRIGGER_REQ_PAYLOAD.pack(500))
    stale = fr.encode(1, Command.TRIGGERED, fr.TRIGGERED_PAYLOAD.pack(1, 5))   # wrong SEQ
    good = fr.encode(2, Command.TRIGGERED, fr.TRIGGERED_PAYLOAD.pack(2, 77))
    bad = bytearray(good)
    bad[6] ^= 0x40                                                              # flipped bit
    peer = ScriptedPeer([(PING1, VERSION1), (trig2, stale + bytes(bad)), (trig2, good)])
    with TriggerBoard(peer.port) as board:
        r = board.trigger(500)
        stats = board.stats
    peer.close()
    assert peer.received == [PING1, trig2, trig2]      # the retry repeats SEQ 2 byte for byte
    assert (r.count, stats.retries, stats.stale_replies, stats.crc_errors) == (2, 1, 1, 1)


def test_transcript_nak_is_device_fault_with_code_and_text():
    trig2 = fr.encode(2, Command.TRIGGER, fr.TRIGGER_REQ_PAYLOAD.pack(1000))
    nak = fr.encode(2, Command.NAK, fr.NAK_PAYLOAD.pack(NakCode.BUSY, Command.TRIGGER))
    peer = ScriptedPeer([(PING1, VERSION1), (trig2, nak)])
    with TriggerBoard(peer.port) as board:
        with pytest.raises(DeviceFault) as ei:
            board.trigger(1000)
    peer.close()
    assert ei.value.code == 0x05
    assert "previous pulse still active" in str(ei.value) and peer.port in str(ei.value)


def test_transcript_wrong_protocol_major_refused():
    version2 = fr.encode(1, Command.VERSION, fr.VERSION_PAYLOAD.pack(2, 0, 1))
    peer = ScriptedPeer([(PING1, version2)])
    with pytest.raises(FirmwareVersionError, match=r"protocol 2\.0, driver needs 1\.x"):
        TriggerBoard(peer.port)
    peer.close()


# -- emulator -----------------------------------------------------------------------------
@pytest.fixture
def emu():
    hits: list[tuple[int, float]] = []
    e = TriggerBoardEmulator(lambda c, t: hits.append((c, t)))
    e.hits = hits
    yield e
    e.close()


def test_emulator_trigger_calls_back_with_board_timestamp(emu):
    with TriggerBoard(emu.port) as board:
        r1 = board.trigger(100)
        time.sleep(0.01)
        r2 = board.trigger(100)
        st = board.status()
    assert [c for c, _ in emu.hits] == [1, 2]
    assert emu.hits[0][1] == pytest.approx(r1.board_time_s, abs=1e-6)
    assert 0.009 < r2.board_time_s - r1.board_time_s < 0.2
    assert st.trigger_count == 2 and not st.output_fault


def test_emulator_silent_board_times_out_naming_the_device(emu):
    with TriggerBoard(emu.port, reply_timeout_s=0.1) as board:
        emu.set_fault(TriggerFault.SILENT)
        t0 = time.monotonic()
        with pytest.raises(CommunicationError, match=r"trigger board .*no reply to TRIGGER seq 2 within 0\.1 s"):
            board.trigger(100)
        assert time.monotonic() - t0 < 0.3
    assert emu.hits == []


def test_emulator_late_answer_is_timeout_then_dropped_as_stale(emu):
    with TriggerBoard(emu.port, reply_timeout_s=0.1) as board:
        emu.set_fault(TriggerFault.LATE, delay_s=0.15)
        with pytest.raises(CommunicationError):
            board.trigger(100)
        emu.set_fault(TriggerFault.NONE)
        time.sleep(0.1)                      # the late answer arrives in the host's buffer
        r = board.trigger(100)
        assert r.count == 2 and board.stats.stale_replies == 1


def test_emulator_corrupt_once_retried_without_second_pulse(emu):
    with TriggerBoard(emu.port) as board:
        emu.set_fault(TriggerFault.CORRUPT_ONCE)
        r = board.trigger(100)
        assert (r.count, board.stats.retries) == (1, 1)
    assert len(emu.hits) == 1


def test_emulator_garbage_is_communication_error_after_one_retry(emu):
    with TriggerBoard(emu.port) as board:
        emu.set_fault(TriggerFault.GARBAGE)
        with pytest.raises(CommunicationError, match="after one retry"):
            board.trigger(100)
        assert board.stats.retries == 1 and board.stats.crc_errors >= 2
    assert len(emu.hits) == 1


def test_emulator_nak_output_fault(emu):
    with TriggerBoard(emu.port) as board:
        emu.set_fault(TriggerFault.NAK, nak_code=NakCode.OUTPUT_FAULT)
        with pytest.raises(DeviceFault) as ei:
            board.trigger(100)
        assert ei.value.code == NakCode.OUTPUT_FAULT and board.status().output_fault
    assert emu.hits == []


def test_emulator_refuses_old_protocol_major():
    with TriggerBoardEmulator(protocol_major=0) as e:
        with pytest.raises(FirmwareVersionError):
            TriggerBoard(e.port)
