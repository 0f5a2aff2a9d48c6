"""The real services of the fleet tests, on loopback only: Mosquitto and moto's S3 server.

.ci/run installs both and starts one of each (``$ACR_TEST_MQTT_URL``, ``$ACR_TEST_S3_URL``);
without them (a plain local ``pytest``) the fixtures start their own on free loopback ports.
Tests that kill or reconfigure a broker always start their own (``Mosquitto``)."""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

LOOPBACK = "127.0.0.1"
MOTO = Path(sys.executable).parent / "moto_server"
START_TIMEOUT_S = 20.0
# moto accepts any key pair; boto3's chain reads them from the environment
S3_ENV = {"AWS_ACCESS_KEY_ID": "test-key", "AWS_SECRET_ACCESS_KEY": "test-secret", "AWS_DEFAULT_REGION": "us-east-1"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def wait_port(port: int, proc: subprocess.Popen | None = None, timeout: float = START_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"service on port {port} exited with {proc.returncode}")
        try:
            with socket.create_connection((LOOPBACK, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"nothing listens on {LOOPBACK}:{port} after {timeout:g} s")


def mosquitto_binary() -> str | None:
    return shutil.which("mosquitto") or next((p for p in ("/usr/sbin/mosquitto",) if Path(p).exists()), None)


class Mosquitto:
    """One broker process on a fixed loopback port; kill -9 and start again on the same port."""

    def __init__(self, workdir: Path, port: int | None = None, passwords: dict[str, str] | None = None,
                 tls: tuple[Path, Path] | None = None, client_ca: Path | None = None) -> None:
        binary = mosquitto_binary()
        if binary is None:
            pytest.skip("mosquitto is not installed (.ci/run installs it: apt-get install mosquitto)")
        self.binary = binary
        self.port = port or free_port()
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.conf = self.workdir / "mosquitto.conf"
        lines = [f"listener {self.port} {LOOPBACK}", "persistence false"]
        if tls is not None:              # (certificate, key) of the server
            lines += [f"certfile {tls[0]}", f"keyfile {tls[1]}"]
        if client_ca is not None:        # clients must show a certificate this CA signed
            lines += [f"cafile {client_ca}", "require_certificate true"]
        if os.geteuid() == 0:       # as root mosquitto drops to its own user, who cannot read pytest's tmp
            lines.append("user root")
        if passwords:
            pwfile = self.workdir / "passwords"
            pwfile.write_text("")
            for user, password in passwords.items():
                subprocess.run(["mosquitto_passwd", "-b", str(pwfile), user, password], check=True,
                               capture_output=True)
            lines += ["allow_anonymous false", f"password_file {pwfile}"]
        else:
            lines.append("allow_anonymous true")
        self.conf.write_text("\n".join(lines) + "\n")
        self.proc: subprocess.Popen | None = None

        self.tls = tls is not None

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://{LOOPBACK}:{self.port}"

    def start(self) -> "Mosquitto":
        log = open(self.workdir / "mosquitto.log", "ab")
        self.proc = subprocess.Popen([self.binary, "-c", str(self.conf)], stdout=log, stderr=subprocess.STDOUT)
        wait_port(self.port, self.proc)
        return self

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()
        self.proc = None

    stop = kill


class MotoS3:
    def __init__(self, workdir: Path, port: int | None = None, tls: tuple[Path, Path] | None = None) -> None:
        if not MOTO.exists():
            pytest.skip("moto_server is not installed (pip install -e '.[test]' brings moto[server])")
        self.port = port or free_port()
        self.workdir = Path(workdir)
        self.tls = tls                   # (certificate, key) of the server: https
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"{'https' if self.tls else 'http'}://{LOOPBACK}:{self.port}"

    def start(self) -> "MotoS3":
        self.workdir.mkdir(parents=True, exist_ok=True)
        log = open(self.workdir / "moto.log", "ab")
        tls = ["-s", "-c", str(self.tls[0]), "-k", str(self.tls[1])] if self.tls else []
        self.proc = subprocess.Popen([str(MOTO), "-H", LOOPBACK, "-p", str(self.port), *tls], stdout=log,
                                     stderr=subprocess.STDOUT, env={**os.environ, **S3_ENV})
        wait_port(self.port, self.proc)
        return self

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.proc = None


def s3_client(url: str, verify: Path | bool = True):
    import boto3

    return boto3.session.Session().client("s3", endpoint_url=url, verify=str(verify) if isinstance(verify, Path)
                                          else verify, aws_access_key_id=S3_ENV["AWS_ACCESS_KEY_ID"],
                                          aws_secret_access_key=S3_ENV["AWS_SECRET_ACCESS_KEY"],
                                          region_name=S3_ENV["AWS_DEFAULT_REGION"])


@pytest.fixture(scope="session")
def s3_url(tmp_path_factory):
    """The S3 server: .ci/run's ($ACR_TEST_S3_URL), else one moto server for the session."""
    url = os.environ.get("ACR_TEST_S3_URL")
    if url:
        yield url
        return
    server = MotoS3(tmp_path_factory.mktemp("moto")).start()
    yield server.url
    server.kill()


@pytest.fixture
def broker(tmp_path):
    """A broker of the test's own (the test may kill and restart it)."""
    b = Mosquitto(tmp_path / "mosquitto").start()
    yield b
    b.kill()


@pytest.fixture(scope="session")
def shared_broker_url(tmp_path_factory):
    """A broker that no test kills: .ci/run's ($ACR_TEST_MQTT_URL), else one for the session."""
    url = os.environ.get("ACR_TEST_MQTT_URL")
    if url:
        yield url
        return
    b = Mosquitto(tmp_path_factory.mktemp("mosquitto")).start()
    yield b.url
    b.kill()


# ------------------------------------------------------------------------------ the rig
RIG_SCRIPT = Path(__file__).resolve().parent / "fleet_rig.py"
SITE = "wall"


def rig_config(tmp_path: Path, rig: str, broker_url: str, *, store_url: str = "", bucket: str = "",
               extra: str = "", retry_max_s: float = 1.0) -> Path:
    """A rig config for tests/fleet_rig.py (retries every second at most: tests wait less)."""
    store = f'store_endpoint = "{store_url}"\nbucket = "{bucket}"\n' if store_url else ""
    path = tmp_path / "acr.toml"
    path.write_text(f"""[daemon]
state_dir = "state"
logs_dir = "logs"
runtime_dir = "run"

[rig]
type = "test"

[sites.{SITE}]
note = "fleet test"

[fleet]
rig = "{rig}"
broker = "{broker_url}"
{store}insecure = true
retry_max_s = {retry_max_s}
{extra}""")
    return path


class RigProcess:
    """tests/fleet_rig.py as a child process, with its control client."""

    def __init__(self, config: Path, env: dict[str, str] | None = None) -> None:
        self.config = config
        self.env = {**os.environ, **S3_ENV, **(env or {})}
        self.proc: subprocess.Popen | None = None
        self.socket = config.parent / "run" / "control.sock"

    def start(self):
        from acr.daemon.control import ControlClient

        log = open(self.config.parent / "rig.log", "ab")
        self.proc = subprocess.Popen([sys.executable, str(RIG_SCRIPT), str(self.config)], stdout=log,
                                     stderr=subprocess.STDOUT, env=self.env)
        client = ControlClient(self.socket, timeout=10)
        deadline = time.monotonic() + START_TIMEOUT_S * 3
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the rig exited with {self.proc.returncode}: see {self.config.parent / 'rig.log'}")
            try:
                if client.request("status")["state"] == "idle":
                    self.client = client
                    return client
            except Exception:
                pass
            time.sleep(0.1)
        raise RuntimeError("the rig did not become idle")

    def run_job(self, cmd: str, timeout: float = 60.0, **fields) -> dict:
        job_id = self.client.request(cmd, site=SITE, **fields)["job_id"]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            job = self.client.request("job", job_id=job_id)["job"]
            if job.get("status") in ("done", "failed"):
                return job
            time.sleep(0.05)
        raise AssertionError(f"job {job_id} did not finish")

    def fleet(self) -> dict:
        return self.client.request("status")["fleet"]

    def wait_drained(self, timeout: float = 60.0) -> dict:
        """Until the outbox is empty; the last fleet status."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            f = self.fleet()
            if f["outbox"]["events"] == 0 and f["outbox"]["uploads"] == 0:
                return f
            time.sleep(0.1)
        raise AssertionError(f"the outbox did not drain: {self.fleet()}")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()

    def stop(self) -> int:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(30)


class Collector:
    """A subscriber to the whole tree (QoS 1) that keeps every message it receives."""

    def __init__(self, url: str) -> None:
        import paho.mqtt.client as mqtt

        from acr.daemon.fleet.settings import parse_broker

        self.messages: list[tuple[str, dict, bool, int]] = []     # (topic, payload, retained, arrival ns)
        u = parse_broker(url)
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"collector-{free_port()}")
        subscribed = __import__("threading").Event()
        self.client.on_message = self._on_message
        self.client.on_subscribe = lambda *a: subscribed.set()
        self.client.on_connect = lambda c, *a: c.subscribe("acr/v1/#", qos=1)
        self.client.connect(u.host, u.port)
        self.client.loop_start()
        assert subscribed.wait(10), "no SUBACK"

    def _on_message(self, client, userdata, msg) -> None:
        from acr.daemon.fleet.topics import decode

        doc = decode(msg.payload)
        if doc is not None:
            self.messages.append((msg.topic, doc, bool(msg.retain), time.monotonic_ns()))

    def of(self, rig: str, kind: str) -> list[dict]:
        """Payloads of ``rig`` whose topic ends in ``kind``, live ones (not retained), first delivery only."""
        seen, out = set(), []
        for topic, doc, retained, _ in list(self.messages):
            if topic.startswith(f"acr/v1/{rig}/") and topic.endswith("/" + kind) and not retained:
                if doc.get("seq") in seen:
                    continue
                seen.add(doc.get("seq"))
                out.append(doc)
        return out

    def wait_for(self, rig: str, kind: str, n: int, timeout: float = 30.0) -> list[dict]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = self.of(rig, kind)
            if len(got) >= n:
                return got
            time.sleep(0.05)
        raise AssertionError(f"{rig}: {len(self.of(rig, kind))} of {n} '{kind}' messages arrived")

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


def make_ca(folder: Path, name: str = "ca") -> tuple[Path, Path, Path]:
    """A CA and a server certificate for 127.0.0.1 signed by it (openssl CLI): (ca, cert, key)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    folder.mkdir(parents=True, exist_ok=True)
    ca, ca_key = folder / f"{name}.pem", folder / f"{name}.key"
    cert, key, csr = folder / f"{name}-server.pem", folder / f"{name}-server.key", folder / f"{name}-server.csr"
    ext = folder / f"{name}-ext.cnf"
    ext.write_text("subjectAltName = IP:127.0.0.1\n")

    def run(*cmd: str) -> None:
        subprocess.run(["openssl", *cmd], check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", f"/CN={name} test CA",
        "-keyout", str(ca_key), "-out", str(ca))
    run("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=127.0.0.1", "-keyout", str(key), "-out", str(csr))
    run("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial", "-days", "2",
        "-extfile", str(ext), "-out", str(cert))
    return ca, cert, key


def make_client_cert(folder: Path, ca_name: str = "ca") -> tuple[Path, Path]:
    """A client certificate signed by make_ca's CA in ``folder``: (cert, key)."""
    ca, ca_key = folder / f"{ca_name}.pem", folder / f"{ca_name}.key"
    cert, key, csr = folder / "client.pem", folder / "client.key", folder / "client.csr"
    subprocess.run(["openssl", "req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=rig", "-keyout", str(key),
                    "-out", str(csr)], check=True, capture_output=True)
    subprocess.run(["openssl", "x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key),
                    "-CAcreateserial", "-days", "2", "-out", str(cert)], check=True, capture_output=True)
    return cert, key


def arrival(collectors: list[Collector], rig: str) -> list[int]:
    """The seq of every first delivery of ``rig``'s queued messages to any of ``collectors`` (a
    collector's client reconnects by itself after a broker restart), in order of arrival."""
    seen, out = set(), []
    messages = sorted((m for c in collectors for m in list(c.messages)), key=lambda m: m[3])
    for topic, doc, retained, _ in messages:
        if topic.startswith(f"acr/v1/{rig}/") and not retained and "seq" in doc and doc["seq"] not in seen:
            seen.add(doc["seq"])
            out.append(doc["seq"])
    return out
