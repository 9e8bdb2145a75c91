"""Hot-push to live servers on loopback (HTTP and Zenoh), and pushes that must not hurt."""

from __future__ import annotations

import json
import threading

import pytest

from mapdream.model.mapdream_model import build_model
from mapdream_trainer.cli import main
from mapdream_trainer.push import (
    ADMIN_TOKEN_ENV,
    Pusher,
    PushError,
    PushTarget,
    announce_http,
    announce_zenoh,
    read_admin_token,
)
from tests.client.conftest import free_port, serving
from tests.server.conftest import TOKEN, decisive
from tests.tiny_models import tiny_config


@pytest.fixture(scope="module")
def versions(tmp_path_factory, tokenizer):
    """Three tiny checkpoints: v1 (served first), v2 and v3 (pushed)."""
    root = tmp_path_factory.mktemp("push")
    out = {}
    for seed, version in enumerate(("v1", "v2", "v3")):
        model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=seed).eval()
        out[version] = decisive(model).save(root / version, version, "push-test")
    return out


@pytest.fixture()
def server(versions):
    with serving(versions["v1"], admin_token=TOKEN) as live:
        yield live


def test_push_over_http_swaps_the_served_model(server, versions):
    assert announce_http(server.url, str(versions["v2"]), "v2", TOKEN) == "v2"
    assert server.service.registry.live.model.version == "v2"


def test_push_over_zenoh_swaps_the_served_model(server, versions):
    served = announce_zenoh(server.zenoh_endpoint, str(versions["v3"]), "v3", TOKEN, 10.0)
    assert served == "v3" and server.service.registry.live.model.version == "v3"


def test_refusals_are_not_retried(server, versions, tmp_path):
    with pytest.raises(PushError, match="HTTP 40[13]") as err:
        announce_http(server.url, str(versions["v2"]), "v2", "wrong-token")
    assert not err.value.retry
    with pytest.raises(PushError) as err:
        announce_http(server.url, str(tmp_path / "missing"), "", TOKEN)
    assert not err.value.retry
    assert server.service.registry.live.model.version == "v1"


def test_a_server_that_is_down_is_retried_then_given_up_without_raising(versions):
    records: list[dict] = []
    url = f"http://127.0.0.1:{free_port()}"
    pusher = Pusher([PushTarget.parse(url)], TOKEN, attempts=3, timeout_s=1.0,
                    report=records.append, backoff_s=0.01)  # fmt: skip
    pusher.push(versions["v2"], "v2")  # returns at once: the training loop goes on
    pusher.close(timeout_s=30)
    (record,) = records
    assert not record["ok"] and record["attempts"] == 3 and "ConnectError" in record["error"]


def test_the_pusher_delivers_in_the_background(server, versions):
    records: list[dict] = []
    done = threading.Event()
    pusher = Pusher([PushTarget.parse(server.url)], TOKEN,
                    report=lambda r: (records.append(r), done.set()))  # fmt: skip
    pusher.push(versions["v2"], "v2")
    assert done.wait(30)
    pusher.close()
    assert records[0]["ok"] and records[0]["served"] == "v2"


def test_push_cli(server, versions, capsys):
    assert main(["push", str(versions["v3"]), "--to", server.url, "--admin-token", TOKEN]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["ok"] and record["served"] == "v3"
    code = main(["push", str(versions["v2"]), "--to", server.url, "--admin-token", "nope",
                 "--attempts", "1"])  # fmt: skip
    assert code == 1 and "HTTP 40" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="push target"):
        main(["push", str(versions["v2"]), "--to", "ftp://x"])


def test_targets_and_tokens_parse(tmp_path, monkeypatch):
    assert PushTarget.parse("http://h:8000/") == PushTarget("http", "http://h:8000")
    assert PushTarget.parse("zenoh") == PushTarget("zenoh", "tcp/127.0.0.1:7447")
    assert str(PushTarget.parse("zenoh:tcp/10.0.0.2:7447")) == "zenoh:tcp/10.0.0.2:7447"
    with pytest.raises(ValueError, match="expected"):
        PushTarget.parse("server:8000")
    (tmp_path / "token").write_text("from-file\n")
    monkeypatch.setenv(ADMIN_TOKEN_ENV, "from-env")
    assert read_admin_token("given", tmp_path / "token") == "given"
    assert read_admin_token("", tmp_path / "token") == "from-file"
    assert read_admin_token("", None) == "from-env"
