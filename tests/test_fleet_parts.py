"""The fleet link's parts one by one: the [fleet] section's rules, the outbox's order, bounds
and durability, the uploader against the real S3 server (multipart, idempotent re-upload, a
stored object that does not match), the topic tree."""
from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from acr.daemon import exit_codes
from acr.daemon.cli import main
from acr.daemon.config import parse_config
from acr.daemon.errors import ConfigError
from acr.daemon.fleet.link_faults import LinkFaults
from acr.daemon.fleet.outbox import Lane, Level, Outbox
from acr.daemon.fleet.settings import parse_broker
from acr.daemon.fleet.topics import decode, encode, parse_topic, site_topic, status_topic
from acr.daemon.fleet.uploader import MULTIPART_BYTES, Uploader, file_digest
from fleet_services import S3_ENV, s3_client, s3_url  # noqa: F401  (fixture)


def _config(fleet: dict, tmp_path: Path, env: dict | None = None):
    return parse_config({"rig": {"type": "test"}, "fleet": fleet}, tmp_path / "acr.toml", env=env or {})


# ------------------------------------------------------------------------------ [fleet]
def test_a_fleet_section_in_clear_text_is_refused_unless_insecure_is_written_out(tmp_path):
    with pytest.raises(ConfigError, match=r"\[fleet\] option 'insecure'.*clear text"):
        _config({"rig": "north", "broker": "mqtt://broker"}, tmp_path)
    with pytest.raises(ConfigError, match="store_endpoint http://s3"):
        _config({"rig": "north", "broker": "mqtts://broker", "store_endpoint": "http://s3", "bucket": "b"}, tmp_path)
    cfg = _config({"rig": "north", "broker": "mqtt://broker:1884", "insecure": True}, tmp_path)
    assert cfg.fleet.broker_url.port == 1884 and not cfg.fleet.broker_url.tls
    cfg = _config({"rig": "north", "broker": "mqtts://broker", "ca_file": "ca.pem",
                   "store_endpoint": "https://s3:9000", "bucket": "acr"}, tmp_path)
    assert cfg.fleet.broker_url.port == 8883 and cfg.fleet.ca_file == tmp_path / "ca.pem"
    assert _config({"rig": "r", "broker": "mqtts://b"}, tmp_path).fleet is not None
    assert parse_config({"rig": {"type": "test"}}, tmp_path / "acr.toml", env={}).fleet is None


@pytest.mark.parametrize("fleet, match", [
    ({"rig": "a/b", "broker": "mqtts://b"}, "option 'rig'"),
    ({"rig": "r", "broker": "http://b"}, "not an mqtt:// or mqtts://"),
    ({"rig": "r", "broker": "mqtts://b:99999"}, "port"),
    ({"rig": "r", "broker": "mqtts://user:pw@b"}, "credentials go in"),
    ({"rig": "r", "broker": "mqtts://b", "store_endpoint": "https://s3"}, "option 'bucket'"),
    ({"rig": "r", "broker": "mqtts://b", "client_cert": "c.pem"}, "go together"),
    ({"rig": "r", "broker": "mqtts://b", "password": "secret"}, "option 'password'"),      # never in the config
    ({"broker": "mqtts://b"}, "option 'rig'"),
])
def test_bad_fleet_sections_name_the_key(tmp_path, fleet, match):
    with pytest.raises(ConfigError, match=match):
        _config(fleet, tmp_path)


def test_secret_files_resolve_in_the_credentials_directory(tmp_path):
    fleet = {"rig": "r", "broker": "mqtts://b", "username": "u", "password_file": "mqtt-password",
             "client_cert": "rig.pem", "client_key": "rig.key"}
    cfg = _config(fleet, tmp_path, env={"CREDENTIALS_DIRECTORY": "/run/credentials/acr.service"})
    assert cfg.fleet.password_file == Path("/run/credentials/acr.service/mqtt-password")
    assert cfg.fleet.client_key == Path("/run/credentials/acr.service/rig.key")
    assert cfg.fleet.client_cert == tmp_path / "rig.pem"               # a certificate is not a secret
    assert _config(fleet, tmp_path).fleet.password_file == tmp_path / "mqtt-password"


def test_config_check_refuses_a_fleet_section_without_tls(tmp_path, capsys):
    path = tmp_path / "acr.toml"
    path.write_text('[rig]\ntype = "emulated"\nscene = "ci_small"\n[fleet]\nrig = "r"\nbroker = "mqtt://127.0.0.1"\n')
    assert main(["config", "check", str(path)]) == exit_codes.CONFIG
    assert "clear text" in capsys.readouterr().err
    path.write_text(path.read_text() + "insecure = true\n")
    assert main(["config", "check", str(path)]) == 0


# ------------------------------------------------------------------------------ outbox
def _outbox(tmp_path: Path, **kw) -> Outbox:
    return Outbox(tmp_path / "outbox.sqlite3", max_items=kw.get("max_items", 100), max_bytes=kw.get("max_bytes", 10**6))


def test_outbox_keeps_order_per_lane_and_survives_reopening(tmp_path):
    box = _outbox(tmp_path)
    seqs = [box.put(Lane.EVENT, f"t/{i}", encode({"v": 1, "i": i})) for i in range(5)]
    up = box.put(Lane.UPLOAD, "key", b"{}")
    assert seqs == sorted(seqs) and up > seqs[-1]
    assert box.oldest(Lane.EVENT).topic == "t/0" and box.oldest(Lane.UPLOAD).seq == up
    box.done(seqs[0])
    box.failed(seqs[1], "no PUBACK")
    assert box.next_job_number() == 1
    box.close()
    again = _outbox(tmp_path)                             # a restart (the file is all there is)
    item = again.oldest(Lane.EVENT)
    assert item.topic == "t/1" and item.attempts == 1 and decode(item.payload) == {"v": 1, "i": 1}
    s = again.stats()
    assert (s.events, s.uploads, s.level) == (4, 1, Level.OK)
    assert again.next_job_number() == 2                   # job numbers are never given twice
    assert again.put(Lane.EVENT, "t/5", b"{}") > up       # nor seqs, even after deletes


def test_outbox_warns_near_its_cap_then_drops_and_counts(tmp_path, caplog):
    box = _outbox(tmp_path, max_items=100)
    with caplog.at_level(logging.WARNING, logger="acr.daemon.fleet.outbox"):
        for i in range(79):
            assert box.put(Lane.EVENT, "t", b"x") is not None
        assert not caplog.records and box.stats().level is Level.OK
        box.put(Lane.EVENT, "t", b"x")
        assert box.stats().level is Level.NEAR_CAP
        assert [r.levelname for r in caplog.records] == ["WARNING"] and "80 % of its cap" in caplog.text
        for i in range(20):
            box.put(Lane.EVENT, "t", b"x")
        assert len(caplog.records) == 1                   # once per crossing, not per item
        assert box.put(Lane.EVENT, "t", b"x") is None    # full: refused, never blocks
    s = box.stats()
    assert (s.events, s.dropped, s.level) == (100, 1, Level.FULL)
    assert "dropped" in caplog.records[-1].getMessage() and caplog.records[-1].levelname == "ERROR"
    box.close()
    assert _outbox(tmp_path, max_items=100).stats().dropped == 1


def test_outbox_bounded_by_bytes(tmp_path):
    box = _outbox(tmp_path, max_bytes=1000)
    assert box.put(Lane.EVENT, "t", b"x" * 900) is not None
    assert box.put(Lane.EVENT, "t", b"x" * 200) is None and box.stats().level is Level.NEAR_CAP


def test_an_unreadable_outbox_is_kept_aside_and_a_new_one_started(tmp_path, caplog):
    (tmp_path / "outbox.sqlite3").write_bytes(b"not a database, just bytes" * 100)
    box = _outbox(tmp_path)
    assert box.put(Lane.EVENT, "t", b"{}") is not None
    assert list(tmp_path.glob("outbox.sqlite3.corrupt-*")) and "unreadable" in caplog.text


def test_an_outbox_killed_mid_write_loses_no_acknowledged_item(tmp_path):
    """kill -9 of a process that queued items: each put() that returned is there afterwards."""
    code = ("import sys, os, signal; sys.path.insert(0, %r)\n"
            "from daemon.fleet.outbox import Outbox, Lane\n"
            "box = Outbox(%r, max_items=10**6, max_bytes=10**9)\n"
            "for i in range(200):\n"
            "    box.put(Lane.EVENT, 't', str(i).encode()); print(i, flush=True)\n"
            "os.kill(os.getpid(), signal.SIGKILL)\n") % (str(Path(__file__).resolve().parents[1]),
                                                         str(tmp_path / "outbox.sqlite3"))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -9
    acknowledged = int(proc.stdout.split()[-1]) + 1
    assert _outbox(tmp_path).stats().events == acknowledged == 200


# ------------------------------------------------------------------------------ uploader
def _settings(tmp_path: Path, url: str, bucket: str):
    return _config({"rig": "r1", "broker": "mqtt://127.0.0.1:1", "store_endpoint": url, "bucket": bucket,
                    "insecure": True}, tmp_path).fleet


def test_uploader_multipart_idempotent_and_verified(tmp_path, s3_url, monkeypatch):
    for k, v in S3_ENV.items():
        monkeypatch.setenv(k, v)
    s3_client(s3_url).create_bucket(Bucket="parts")
    big = tmp_path / "big.rrd"
    big.write_bytes(os.urandom(2 * MULTIPART_BYTES + 12345))          # three parts
    small = tmp_path / "result.json"
    small.write_bytes(b'{"outcome": "converged"}')
    box = _outbox(tmp_path)
    up = Uploader(_settings(tmp_path, s3_url, "parts"), box, LinkFaults())
    for key, path in (("r1/wall/j/recording.rrd", big), ("r1/wall/j/result.json", small)):
        box.put(Lane.UPLOAD, key, encode({"path": str(path), "site": "wall", "job": "j"}))
    for _ in range(2):
        item = box.oldest(Lane.UPLOAD)
        up._send(item)
        box.done(item.seq)
    head = s3_client(s3_url).head_object(Bucket="parts", Key="r1/wall/j/recording.rrd")
    local = file_digest(big)
    assert head["ETag"].strip('"') == local.etag and local.etag.endswith("-3")
    assert head["Metadata"]["sha256"] == local.sha256 and head["ContentLength"] == big.stat().st_size
    announced = [decode(box.oldest(Lane.EVENT).payload)]
    assert announced[0]["key"] == "r1/wall/j/recording.rrd" and announced[0]["sha256"] == local.sha256
    # the same item again (a kill -9 between the upload and the delete): not sent twice
    def send_again(key: str, path: Path) -> None:
        seq = box.put(Lane.UPLOAD, key, encode({"path": str(path), "site": "wall", "job": "j"}))
        up._send(box.oldest(Lane.UPLOAD))
        box.done(seq)

    send_again("r1/wall/j/recording.rrd", big)
    assert (up.uploaded, up.skipped) == (3, 1)
    # an object that differs from the file under the same key is replaced, then verified
    s3_client(s3_url).put_object(Bucket="parts", Key="r1/wall/j/result.json", Body=b"other bytes",
                                 Metadata={"sha256": file_digest(small).sha256})
    send_again("r1/wall/j/result.json", small)
    assert (up.uploaded, up.skipped) == (4, 1)
    assert s3_client(s3_url).get_object(Bucket="parts", Key="r1/wall/j/result.json")["Body"].read() == small.read_bytes()


def test_file_digest_etag_rule():
    import hashlib
    import tempfile

    with tempfile.NamedTemporaryFile() as f:
        f.write(b"a" * 10 + b"b" * 10)
        f.flush()
        d = file_digest(Path(f.name), part_bytes=10)
        parts = hashlib.md5(b"a" * 10).digest() + hashlib.md5(b"b" * 10).digest()
        assert d.etag == hashlib.md5(parts).hexdigest() + "-2"
        assert file_digest(Path(f.name), part_bytes=64).etag == hashlib.md5(b"a" * 10 + b"b" * 10).hexdigest()


# ------------------------------------------------------------------------------ topics
def test_topic_tree_round_trip():
    assert parse_topic(status_topic("north")) == ("north", None, "status")
    assert parse_topic(site_topic("north", "wall", "result")) == ("north", "wall", "result")
    assert parse_topic("acr/v2/north/status") is None and parse_topic("acr/v1/north/wall/other") is None
    assert decode(b'{"v": 2}') is None and decode(b"not json") is None
    with pytest.raises(ValueError):
        parse_broker("mqtt://")


# ------------------------------------------------------------------------------ publisher
def test_an_event_leaves_the_outbox_only_after_its_puback(tmp_path):
    """A broker that accepts the connection and the PUBLISH but dies before its PUBACK (a
    loopback socket speaking just CONNACK): the event is still queued, and is sent again."""
    import socket
    import threading
    import time

    from acr.daemon.fleet.publisher import Publisher

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(4)
    publishes: list[bytes] = []

    def serve() -> None:
        for _ in range(2):                       # two connections: the first one dies before PUBACK
            conn, _ = server.accept()
            conn.settimeout(10)
            conn.recv(4096)                      # CONNECT
            conn.sendall(bytes([0x20, 0x02, 0x00, 0x00]))     # CONNACK, accepted
            received = b""
            while b"acr/v1/r1/wall/job" not in received:     # the status, then the event
                chunk = conn.recv(4096)
                if not chunk:
                    break
                received += chunk
            publishes.append(received)
            conn.close()                         # no PUBACK
    threading.Thread(target=serve, daemon=True).start()
    settings = _config({"rig": "r1", "broker": f"mqtt://127.0.0.1:{server.getsockname()[1]}", "insecure": True,
                        "retry_max_s": 0.5}, tmp_path).fleet
    box = _outbox(tmp_path)
    box.put(Lane.EVENT, "acr/v1/r1/wall/job", encode({"v": 1, "job": "000001-x"}))
    pub = Publisher(settings, box, LinkFaults(), lambda: {"v": 1, "rig": "r1", "state": "idle"})
    pub.start()
    try:
        deadline = time.monotonic() + 20
        while sum(b"acr/v1/r1/wall/job" in p for p in publishes) < 2:
            assert time.monotonic() < deadline, publishes
            time.sleep(0.05)
        assert box.stats().events == 1 and pub.sent == 0          # sent twice, acknowledged never: kept
    finally:
        pub.close()
        server.close()


def test_acr_status_line_says_how_full_the_outbox_is_and_names_the_faults():
    from acr.daemon.fleet.commands import link_line

    link = {"rig": "north", "broker": "mqtts://b", "connected": False, "faults": [
        {"fault": "broker_auth", "message": "mqtts://b refused the connection: Not authorized"}],
        "outbox": {"events": 15000, "uploads": 1200, "max_items": 20000, "level": "near_cap", "dropped": 3}}
    text = link_line(link)
    assert text.splitlines() == [
        "fleet: rig north, broker mqtts://b NOT connected; outbox 15000 events, 1200 uploads waiting "
        "(16200 of 20000, near cap, 3 dropped)",
        "  link fault broker_auth: mqtts://b refused the connection: Not authorized"]


def test_store_over_tls_checked_against_the_ca_file(tmp_path, monkeypatch):
    """https store with ca_file: uploaded and verified; a CA that did not sign the store's
    certificate: the named fault store_tls, the item kept."""
    from fleet_services import MotoS3, make_ca

    from acr.daemon.fleet.uploader import UploadError

    for k, v in S3_ENV.items():
        monkeypatch.setenv(k, v)
    ca, cert, key = make_ca(tmp_path / "pki")
    other_ca, _, _ = make_ca(tmp_path / "other", "other")
    store = MotoS3(tmp_path / "moto", tls=(cert, key)).start()
    try:
        s3_client(store.url, verify=ca).create_bucket(Bucket="tls")
        f = tmp_path / "result.json"
        f.write_bytes(b'{"outcome": "converged"}')
        for name, ca_file in (("good", ca), ("bad", other_ca)):
            settings = _config({"rig": "r1", "broker": "mqtts://127.0.0.1:1", "store_endpoint": store.url,
                                "bucket": "tls", "ca_file": str(ca_file)}, tmp_path).fleet
            box = Outbox(tmp_path / f"{name}.sqlite3", max_items=100, max_bytes=10**6)
            box.put(Lane.UPLOAD, "r1/wall/j/result.json", encode({"path": str(f), "site": "wall", "job": "j"}))
            up = Uploader(settings, box, LinkFaults())
            if name == "good":
                up._send(box.oldest(Lane.UPLOAD))
                assert up.uploaded == 1
            else:
                with pytest.raises(UploadError) as err:
                    up._send(box.oldest(Lane.UPLOAD))
                assert err.value.fault.value == "store_tls" and "certificate verify failed" in str(err.value)
        head = s3_client(store.url, verify=ca).head_object(Bucket="tls", Key="r1/wall/j/result.json")
        assert head["Metadata"]["sha256"] == file_digest(f).sha256
    finally:
        store.kill()
