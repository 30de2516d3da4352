"""`pcljax train --wandb PROJECT`: Weights & Biases logging in offline mode, read back
from the offline run's transaction log."""

import hashlib
import json
import shutil
import struct
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pcljax import io
from pcljax.cli import app
from pcljax.summary import scalars

pytest.importorskip("wandb", reason="needs the wandb extra: pip install 'pcljax[wandb]'")

#: metric fields that are timings, not results
TIMINGS = ("env_steps_per_s", "chunk_seconds")
#: the keys W&B adds to every history row
OWN = ("_step", "_runtime", "_timestamp")


@pytest.fixture(scope="module")
def offline(tmp_path_factory):
    """W&B in offline mode, its settings and caches in a temporary folder."""
    home = tmp_path_factory.mktemp("wandb-home")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("WANDB_MODE", "offline")
        patch.setenv("WANDB_SILENT", "true")
        for name in ("WANDB_CONFIG_DIR", "WANDB_CACHE_DIR", "WANDB_DATA_DIR"):
            patch.setenv(name, str(home / name.lower()))
        yield


@pytest.fixture(scope="module")
def sets(tiny_overrides):
    return [a for o in tiny_overrides for a in ("--set", o)]


def train(out: Path, sets: list[str], *extra: str) -> None:
    result = CliRunner().invoke(app, ["train", "--steps", "800", "--seeds", "2", "--out",
                                      str(out), "--no-progress", "--set", "checkpoint_every=400",
                                      *sets, *extra])
    assert result.exit_code == 0, result.output


@pytest.fixture(scope="module")
def logged(offline, sets, tmp_path_factory):
    """A finished tiny run logged to W&B (read-only for the tests: copy to change it)."""
    out = tmp_path_factory.mktemp("wandb") / "run"
    train(out, sets, "--wandb", "pcljax-tests")
    return out


def wandb_records(run: Path) -> list:
    """The records of an offline W&B run folder's `run-<id>.wandb` log: a 7-byte
    header, then LevelDB log framing (32 KiB blocks of chunks: crc u32, length u16,
    type u8: 1 whole, 2 first, 3 middle, 4 last), each record a `Record` proto."""
    from wandb.proto import wandb_internal_pb2

    (file,) = run.glob("run-*.wandb")
    data, block, at, pending, records = file.read_bytes(), 32768, 7, b"", []
    while at + 7 <= len(data):
        if block - at % block < 7:  # a block's tail too short for a header is padding
            at += block - at % block
            continue
        _, length, kind = struct.unpack("<IHB", data[at:at + 7])
        pending += data[at + 7:at + 7 + length]
        at += 7 + length
        if kind in (1, 4):
            records.append(wandb_internal_pb2.Record.FromString(pending))
            pending = b""
    return records


def offline_runs(out: Path) -> list[Path]:
    return sorted((out / "wandb").glob("offline-run-*"))


def history(run: Path) -> dict[int, dict]:
    """env step -> the logged values of that step (W&B's own keys left out; an image's
    fields under "<key>.<field>")."""
    rows: dict[int, dict] = {}
    for record in wandb_records(run):
        if record.WhichOneof("record_type") == "history":
            row = {".".join(item.nested_key) or item.key: json.loads(item.value_json)
                   for item in record.history.item}
            rows.setdefault(row["_step"], {}).update(
                {k: v for k, v in row.items() if k not in OWN})
    return rows


def test_wandb_gets_the_scalars_config_and_figures(logged):
    (run,) = offline_runs(logged)
    rows = history(run)
    records = io.read_metrics(logged)
    assert sorted(rows) == [r["step"] for r in records] == [400, 800]
    for record in records:  # the scalars TensorBoard gets, each of them
        got = {k: v for k, v in rows[record["step"]].items() if not k.startswith("figures/")}
        assert got == pytest.approx(scalars(record))
    assert {"coverage/run1", "sac/critic_loss/mean"} <= set(rows[800])
    (start,) = [r.run for r in wandb_records(run) if r.WhichOneof("record_type") == "run"]
    config = {item.key: json.loads(item.value_json) for item in start.config.update
              if item.key != "_wandb"}
    assert config == json.loads((logged / io.CONFIG_FILE).read_text())
    assert (start.project, start.display_name) == ("pcljax-tests", "run")
    assert start.run_id == (logged / "wandb" / "run-id").read_text().strip()
    for name in ("coverage", "goals"):  # the figures, as drawn into the run folder
        image = {k.split(".", 1)[1]: v for k, v in rows[800].items()
                 if k.startswith(f"figures/{name}.")}
        assert image["_type"] == "image-file"
        drawn = (logged / f"{name}.png").read_bytes()
        assert image["sha256"] == hashlib.sha256(drawn).hexdigest()
        assert (run / "files" / image["path"]).read_bytes() == drawn
    (end,) = [r.exit for r in wandb_records(run) if r.WhichOneof("record_type") == "exit"]
    assert end.exit_code == 0


def test_a_run_without_wandb_is_unchanged(logged, sets, tmp_path):
    """The same seeds give the same metrics with and without --wandb; without it, no
    W&B files."""
    plain = tmp_path / "plain"
    train(plain, sets)
    assert not (plain / "wandb").exists()

    def results(out):
        return [{k: v for k, v in r.items() if k not in TIMINGS} for r in io.read_metrics(out)]

    assert results(plain) == results(logged)


def test_a_resumed_run_continues_its_wandb_run(logged, tmp_path):
    """A run stopped after checkpoint 400 resumes into the same W&B run and logs only
    the records past what the W&B run had."""
    out = tmp_path / "run"
    shutil.copytree(logged, out)
    shutil.rmtree(out / io.CHECKPOINT_DIR / "800")
    first = io.read_metrics(out)[0]
    (out / io.METRICS_FILE).write_text(json.dumps(first) + "\n")
    result = CliRunner().invoke(app, ["train", "--resume", str(out), "--no-progress",
                                      "--wandb", "pcljax-tests"])
    assert result.exit_code == 0, result.output
    earlier, resumed = offline_runs(out)
    ids = {r.run.run_id for run in (earlier, resumed) for r in wandb_records(run)
           if r.WhichOneof("record_type") == "run"}
    assert ids == {(out / "wandb" / "run-id").read_text().strip()}
    assert sorted(history(resumed)) == [800]
    assert history(resumed)[800]["coverage/mean"] == history(earlier)[800]["coverage/mean"]


def test_wandb_without_a_project_or_a_login_is_refused(tmp_path, monkeypatch):
    """Refused before anything is written: an empty project name; online W&B without an
    API key."""
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["train", "--out", str(out), "--wandb", " "])
    assert result.exit_code == 2 and "--wandb needs a project name" in result.stderr
    monkeypatch.setenv("WANDB_MODE", "online")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "config"))
    monkeypatch.setenv("NETRC", str(tmp_path / "netrc"))
    import wandb

    wandb.teardown()  # an offline run earlier in this process leaves W&B's settings offline
    result = CliRunner().invoke(app, ["train", "--out", str(out), "--steps", "800",
                                      "--wandb", "p"])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("pcljax: error: --wandb: No API key configured")
    assert lines[-1].endswith("(or set WANDB_MODE=offline)")
    assert not out.exists()
