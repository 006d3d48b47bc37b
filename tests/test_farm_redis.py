"""Redis URLs, passwords and TLS, through the ledger and through real Celery workers.

The worker tests use a job whose sequence could not be read at planning time: a real
``farm worker`` (Celery prefork worker process) takes its message over the
password-protected or TLS connection, claims it in the ledger and fails it as
``bad_input`` without starting Blender, which proves the whole path in seconds.
"""

from __future__ import annotations

import shutil
import ssl
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis
from farm_testing import free_port, wait_for
from redis.backoff import NoBackoff
from redis.retry import Retry

from farm.broker.celery_app import make_celery, publish_jobs
from farm.broker.connection import parse_redis_url
from farm.broker.embedded_redis import EmbeddedRedis
from farm.errors import SettingsError
from farm.local.run import start_local_worker, stop_local_worker
from farm.scheduler.ledger import JobState, Ledger
from farm.scheduler.plan import RunSettings, make_job
from farm.settings import FarmSettings
from farm.worker.runner import check_redis

pytestmark = pytest.mark.redis

DEBIAN_REDIS = shutil.which("redis-server", path="/usr/bin:/usr/local/bin")
PASSWORD = "s3cr:et/p@ss word"  # characters that must be percent-encoded in a URL


# -- URL parsing ---------------------------------------------------------------------


def test_plain_url_with_password_and_db() -> None:
    t = parse_redis_url("redis://:p%40ss@redis.lab:6390/3")
    assert (t.host, t.port, t.db, t.password, t.tls) == ("redis.lab", 6390, 3, "p@ss", False)
    assert t.display == "redis://:***@redis.lab:6390/3"
    assert "p@ss" not in t.display
    assert t.broker_url == "redis://:p%40ss@redis.lab:6390/3"
    assert t.broker_use_ssl is None
    kw = t.redis_kwargs()
    assert kw["password"] == "p@ss" and kw["db"] == 3 and "ssl" not in kw


def test_acl_user_and_defaults() -> None:
    t = parse_redis_url("redis://farm:pw@10.0.0.5")
    assert (t.username, t.password, t.port, t.db) == ("farm", "pw", 6379, 0)
    assert t.display == "redis://farm:***@10.0.0.5:6379/0"


def test_tls_url_options() -> None:
    t = parse_redis_url(
        "rediss://:pw@r.example:6380/1?ssl_cert_reqs=required&ssl_ca_certs=/etc/ca.pem"
        "&ssl_certfile=/c.pem&ssl_keyfile=/c.key&ssl_check_hostname=true"
    )
    assert t.tls and t.port == 6380 and t.db == 1
    assert t.ssl_options == {
        "ssl_cert_reqs": ssl.CERT_REQUIRED,
        "ssl_ca_certs": "/etc/ca.pem",
        "ssl_certfile": "/c.pem",
        "ssl_keyfile": "/c.key",
        "ssl_check_hostname": True,
    }
    assert t.broker_use_ssl == {
        "ssl_cert_reqs": ssl.CERT_REQUIRED,
        "ssl_ca_certs": "/etc/ca.pem",
        "ssl_certfile": "/c.pem",
        "ssl_keyfile": "/c.key",
    }
    assert t.broker_url.startswith("rediss://:pw@r.example:6380/1")
    # Certificates are checked unless the URL says otherwise.
    assert parse_redis_url("rediss://h").ssl_options["ssl_cert_reqs"] == ssl.CERT_REQUIRED
    assert (
        parse_redis_url("rediss://h?ssl_cert_reqs=none").ssl_options["ssl_cert_reqs"]
        == ssl.CERT_NONE
    )


def test_unix_socket_forms() -> None:
    a = parse_redis_url("unix:///run/redis/r.sock?db=2&password=x")
    b = parse_redis_url("redis+socket:///run/redis/r.sock?virtual_host=2")
    assert (a.path, a.db, a.password) == ("/run/redis/r.sock", 2, "x")
    assert (b.path, b.db) == ("/run/redis/r.sock", 2)
    assert a.broker_url == "redis+socket://:x@/run/redis/r.sock?virtual_host=2"
    assert a.redis_kwargs()["unix_socket_path"] == "/run/redis/r.sock"


@pytest.mark.parametrize(
    ("url", "match"),
    [
        ("http://h:1", "expected scheme"),
        ("redis://", "expected a host"),
        ("redis://h:port", "port is not a number"),
        ("redis://h/abc", "must be a number"),
        ("redis://h?ssl_ca_certs=/x", "needs the rediss:// scheme"),
        ("rediss://h?ssl_cert_reqs=maybe", "ssl_cert_reqs must be one of"),
        ("redis://h?timeout=3", "unknown parameters"),
        ("unix://relative.sock", "absolute socket path"),
    ],
)
def test_bad_urls_are_refused_clearly(url: str, match: str) -> None:
    with pytest.raises(SettingsError, match=match):
        parse_redis_url(url)


def test_the_password_never_appears_in_errors() -> None:
    with pytest.raises(SettingsError) as e:
        parse_redis_url("redis://:hunter2@h/abc")
    assert "hunter2" not in str(e.value)


# -- a real password-protected server, ledger and worker --------------------------------


def _placeholder_job(tmp: Path, run_name: str) -> tuple[RunSettings, object]:
    run = RunSettings(
        name=run_name, dataset_root=tmp / "d", smpl_dir=tmp / "m", output_root=tmp / "out"
    )
    why = f"{tmp / 'd/sequenceFiles/train/broken.pkl'}, key 'poses': expected an (N, 72) array"
    return run, make_job(run, "train", "broken", 0, 0, 1, 1, plan_error=why)


def _worker_round_trip(url: str, tmp: Path, settings: FarmSettings) -> None:
    """Submit one job over ``url``; a real worker must take it and fail it as bad input."""
    target = parse_redis_url(url)
    led = Ledger(target.client(), settings)
    run, job = _placeholder_job(tmp, "auth")
    led.create_run(run)
    assert led.add_jobs([job], enqueue=True) == [job.job_id]  # type: ignore[attr-defined]
    publish_jobs(make_celery(target, settings), [job.job_id], settings.queue)  # type: ignore[attr-defined]
    w = start_local_worker(url, "auth-worker", settings, tmp / "logs")
    try:
        rec = wait_for(
            lambda: (r := led.job(job.job_id)) and r.state is JobState.FAILED and r,  # type: ignore[attr-defined]
            90,
            f"the worker to fail the job (log: {w.log_path})",
        )
    finally:
        stop_local_worker(w)
    assert rec.failure_class == "bad_input" and "'poses'" in rec.message  # type: ignore[attr-defined]
    (a,) = led.attempts(job.job_id)  # type: ignore[attr-defined]
    assert a.worker.startswith("auth-worker:")


@pytest.fixture()
def password_server(tmp_path: Path) -> Iterator[EmbeddedRedis]:
    srv = EmbeddedRedis(tmp_path / "redis", port=free_port(), password=PASSWORD).start()
    yield srv
    srv.close()


def test_password_protected_redis(password_server: EmbeddedRedis, tmp_path: Path) -> None:
    port = password_server.port
    from urllib.parse import quote

    good = f"redis://:{quote(PASSWORD, safe='')}@127.0.0.1:{port}/0"
    with pytest.raises(SettingsError, match="needs a password"):
        check_redis(f"redis://127.0.0.1:{port}/0")
    with pytest.raises(SettingsError, match="refused the credentials"):
        check_redis(f"redis://:wrong@127.0.0.1:{port}/0")
    assert check_redis(good).ping()
    _worker_round_trip(good, tmp_path, FarmSettings(lease_s=10))


def _make_certs(d: Path) -> dict[str, Path]:
    """A CA and a server certificate for 127.0.0.1, with the openssl command line."""
    d.mkdir(parents=True, exist_ok=True)
    ca_key, ca, key, csr, crt = (
        d / n for n in ("ca.key", "ca.pem", "srv.key", "srv.csr", "srv.pem")
    )
    ext = d / "ext.cnf"
    ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=farm-test-ca",
        "-keyout", str(ca_key), "-out", str(ca))  # fmt: skip
    run("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=127.0.0.1", "-keyout", str(key),
        "-out", str(csr))  # fmt: skip
    run("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
        "-days", "2", "-out", str(crt), "-extfile", str(ext))  # fmt: skip
    return {"ca": ca, "cert": crt, "key": key}


@pytest.mark.skipif(
    DEBIAN_REDIS is None or shutil.which("openssl") is None,
    reason="needs Debian's redis-server (built with TLS) and openssl: run scripts/setup.sh",
)
def test_tls_redis(tmp_path: Path) -> None:
    certs = _make_certs(tmp_path / "certs")
    port = free_port()
    srv = EmbeddedRedis(
        tmp_path / "redis",
        executable=DEBIAN_REDIS,
        password="tls-pass",
        extra_config={
            "tls-port": str(port),
            "tls-cert-file": str(certs["cert"]),
            "tls-key-file": str(certs["key"]),
            "tls-ca-cert-file": str(certs["ca"]),
            "tls-auth-clients": "no",
        },
    ).start()
    try:
        url = f"rediss://:tls-pass@127.0.0.1:{port}/0?ssl_cert_reqs=required&ssl_ca_certs={certs['ca']}"
        assert check_redis(url).ping()
        # Without the CA the server's certificate is not trusted: refused, not ignored.
        with pytest.raises((SettingsError, redis.ConnectionError)):
            parse_redis_url(f"rediss://:tls-pass@127.0.0.1:{port}/0").client(
                retry=Retry(NoBackoff(), 0), socket_timeout=5
            ).ping()
        _worker_round_trip(url, tmp_path, FarmSettings(lease_s=10))
    finally:
        srv.close()


def test_celerys_hard_limit_leaves_a_finished_render_its_wait_for_the_ledger() -> None:
    """Celery's hard time limit counts from the task's start: it must not kill a task
    that rendered for the whole job timeout and then waits out a ledger outage and its
    upload (record_patience_s, s3_upload_timeout_s), or the finished render is lost."""
    settings = FarmSettings(job_timeout_s=1800, record_patience_s=3600, s3_upload_timeout_s=900)
    app = make_celery(parse_redis_url("redis://127.0.0.1:1/0"), settings)
    assert app.conf.task_time_limit > 1800 + 3600 + 900
