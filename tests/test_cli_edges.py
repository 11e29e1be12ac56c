"""Command-line edges of train.gsmr / train.matcher / eval.*: one line saying what is wrong
and a non-zero exit, or the stated fallback (an unreadable latest checkpoint: the previous
one, said so; a resume: each step logged once).

Most edges fail before anything compiles (a few seconds in all). The resume edges need a
trained workdir: one tiny GSMR-CNN run (4 steps, checkpoints at 2 and 4) is trained once
for the module and copied by each (marked slow: the tiny model's training step alone
compiles for about a minute of CPU). The XLA compilation cache is on for this module, so
a resumed run loads the step the first run compiled instead of compiling it again.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtog import workdir as workdirs
from train import gsmr, loop

sys.path.insert(0, str(Path(__file__).parent))
from test_data_pipeline import write_toy_ocid  # noqa: E402

# The tiny config made smaller still: nothing here needs it to learn, only to run.
FAST = ["--config", "tiny", "--no-progress", "--batch-size", "1",
        "--set", "model.image_size=(64, 96)", "--set", "model.target_size=16",
        "--set", "train.log_every=1", "--set", "train.checkpoint_every=2",
        "--set", "train.keep_checkpoints=3", "--set", "train.prefetch='thread'",
        "--set", "optim.warmup_steps=1"]


def _write_dataset(root: Path) -> Path:
    return write_toy_ocid(root, scenes=4, k=2)


@pytest.fixture(scope="module")
def compile_cache(tmp_path_factory):
    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes")
    old = {k: getattr(jax.config, k) for k in keys}
    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("xla_cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    yield
    for k, v in old.items():
        jax.config.update(k, v)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return _write_dataset(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="module")
def trained(tmp_path_factory, data, compile_cache):
    """``(workdir, final params)`` of a 4-step tiny run (checkpoints at steps 2 and 4)."""
    wd = tmp_path_factory.mktemp("run") / "w"
    assert gsmr.main(FAST + ["--data", str(data), "--workdir", str(wd), "--steps", "4"]) == 0
    return wd, workdirs.restore_variables(wd)[0]["params"]


def one_error_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def copy_of(trained, tmp_path) -> Path:
    wd = tmp_path / "w"
    shutil.copytree(trained[0], wd)
    return wd


def same_params(a, b) -> None:
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# --------------------------------------------------------------------------- bad flags
@pytest.mark.parametrize("steps", ["-1", "0"])
def test_steps_below_one(steps, data, tmp_path, capsys):
    rc = gsmr.main(FAST + ["--data", str(data), "--workdir", str(tmp_path / "w"), "--steps", steps])
    assert rc == 2
    assert one_error_line(capsys) == f"error: train.steps must be an integer >= 1, got {steps}"
    assert not (tmp_path / "w").exists()


def test_batch_size_zero(data, tmp_path, capsys):
    rc = gsmr.main([*FAST, "--data", str(data), "--workdir", str(tmp_path / "w"), "--batch-size", "0"])
    assert rc == 2
    assert one_error_line(capsys) == "error: train.batch_size must be an integer >= 1, got 0"


def test_set_with_a_bad_value_names_the_key(data, tmp_path, capsys):
    rc = gsmr.main(FAST + ["--data", str(data), "--workdir", str(tmp_path / "w"), "--set", "optim.lr=abc"])
    assert rc == 2
    assert one_error_line(capsys) == ("error: --set 'optim.lr=abc': optim.lr must be a number (now 0.0015), "
                                      "got 'abc'")
    rc = gsmr.main(FAST + ["--data", str(data), "--set", "optim.lrr=1"])
    assert rc == 2 and "unknown key 'lrr'" in one_error_line(capsys)
    rc = gsmr.main(FAST + ["--data", str(data), "--set", "model.backbone=3"])
    assert rc == 2 and "model.backbone must be a string" in one_error_line(capsys)


def test_data_that_does_not_exist(tmp_path, capsys):
    rc = gsmr.main(FAST + ["--data", str(tmp_path / "nowhere"), "--workdir", str(tmp_path / "w")])
    assert rc == 2
    assert one_error_line(capsys) == f"error: --data {tmp_path / 'nowhere'}: no such folder"
    (tmp_path / "empty").mkdir()
    rc = gsmr.main(FAST + ["--data", str(tmp_path / "empty"), "--workdir", str(tmp_path / "w")])
    assert rc == 2 and "empty: no data_split folder" in one_error_line(capsys)


# --------------------------------------------------------------------------- workdirs
def test_broken_config_json_on_resume(data, tmp_path, capsys):
    wd = tmp_path / "w"
    wd.mkdir()
    (wd / "config.json").write_text('{"train": {"steps": 4,')
    rc = gsmr.main(FAST + ["--data", str(data), "--workdir", str(wd), "--steps", "6"])
    assert rc == 2
    assert one_error_line(capsys) == (f"error: {wd / 'config.json'}: not valid JSON "
                                      "(Expecting property name enclosed in double quotes at line 1 column 23)")


@pytest.mark.slow
def test_finished_run_reports_its_logged_loss(trained, data, capsys):
    wd, _ = trained
    rc = gsmr.main(FAST + ["--data", str(data), "--workdir", str(wd), "--steps", "4"])
    out = capsys.readouterr().out
    assert rc == 0 and "nothing to train" in out
    last = workdirs.read_metrics(wd)[-1]
    assert last["step"] == 4 and f"loss {last['loss']:.4f}" in out and "nan" not in out


@pytest.mark.slow
def test_corrupt_latest_checkpoint_falls_back_and_each_step_is_logged_once(trained, data, tmp_path, capsys):
    """Step 4's arrays are garbage, and the log has rows past step 2 plus a line torn by a
    kill mid-write: the run says so, resumes at step 2, logs steps 3-4 once and ends with
    the unbroken run's parameters."""
    wd = copy_of(trained, tmp_path)
    for f in (wd / "checkpoints" / "4" / "default").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(b"garbage")
    with open(wd / "metrics.jsonl", "a") as f:
        f.write('{"step": 5, "lo')
    rc = gsmr.main(FAST + ["--data", str(data), "--workdir", str(wd), "--steps", "4"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    warn = [line for line in cap.err.splitlines() if "unreadable" in line]
    assert len(warn) == 1 and "checkpoint step 4 in" in warn[0] and "using step 2" in warn[0]
    assert "resuming from" in cap.out and "at step 2 (3 metrics.jsonl rows after it dropped" in cap.out
    assert (wd / "checkpoints_unreadable" / "4").is_dir()
    assert workdirs.checkpoint_steps(wd) == [2, 4]
    assert [r["step"] for r in workdirs.read_metrics(wd)] == [1, 2, 3, 4]
    same_params(workdirs.restore_variables(wd)[0]["params"], trained[1])   # the run an unbroken one is


@pytest.mark.slow
def test_no_readable_checkpoint_is_one_line(trained, data, tmp_path, capsys):
    wd = copy_of(trained, tmp_path)
    for step in ("2", "4"):
        (wd / "checkpoints" / step / "default" / "_METADATA").unlink()
    rc = gsmr.main(FAST + ["--data", str(data), "--workdir", str(wd), "--steps", "4"])
    assert rc == 2
    line = one_error_line(capsys)
    assert f"error: {wd.absolute() / 'checkpoints'}: no readable checkpoint: step 4: " in line and "; step 2: " in line
    assert workdirs.checkpoint_steps(wd) == [2, 4]                  # nothing moved


def _small_checkpoints(wd: Path, steps=(1, 2)) -> None:
    """A workdir with checkpoints of a two-leaf state at ``steps`` (step k: params = k)."""
    mngr = loop.checkpoint_manager(wd)
    for k in steps:
        state = loop.TrainState(step=jnp.asarray(k, jnp.int32), params={"w": jnp.full((3,), float(k))},
                                opt_state={}, extra={})
        loop.save_checkpoint(mngr, state)
    mngr.wait_until_finished()
    mngr.close()


def test_reading_checkpoints_falls_back_and_prints_no_orbax_warnings(tmp_path, capsys, caplog):
    """What the predictor and eval read: the latest readable step, said once on stderr,
    and nothing from orbax (it warned about metadata on every read)."""
    import logging
    wd = tmp_path / "w"
    _small_checkpoints(wd)
    with caplog.at_level(logging.INFO):
        variables, step = workdirs.restore_variables(wd)
        assert step == 2 and float(variables["params"]["w"][0]) == 2.0
        assert workdirs.checkpoint_steps(wd) == [1, 2]
        for f in (wd / "checkpoints" / "2" / "default" / "d").iterdir():
            f.write_bytes(b"garbage")
        variables, step = workdirs.restore_variables(wd)
    assert step == 1 and float(variables["params"]["w"][0]) == 1.0
    noise = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert not noise, noise
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"warning: checkpoint step 2 in {wd.absolute() / 'checkpoints'} "
                                               "unreadable (ValueError: ") and err[0].endswith("using step 1")
    assert workdirs.checkpoint_steps(wd) == [1, 2]               # a reader moves nothing
    with pytest.raises(workdirs.WorkdirError, match="no readable checkpoint: step 2: ValueError"):
        workdirs.restore_variables(wd, step=2)                    # asked for: no fallback


def test_eval_commands_name_the_broken_file(tmp_path, capsys):
    from eval import gsmr as eg
    from eval import matcher as em
    from eval import predict as ep
    rc = eg.main(["--workdir", str(tmp_path / "none"), "--split", "image", "--no-progress"])
    assert rc == 2 and one_error_line(capsys) == f"error: {tmp_path / 'none' / 'config.json'}: missing " \
                                                 f"(is {tmp_path / 'none'} a training workdir?)"
    wd = tmp_path / "w"
    wd.mkdir()
    (wd / "config.json").write_text("[]")
    rc = em.main(["--workdir", str(wd)])
    assert rc == 2 and one_error_line(capsys) == f"error: {wd / 'config.json'}: expected a JSON object, got list"
    rc = eg.main(["--workdir", str(wd), "--split", "image", "--no-progress"])
    assert rc == 2 and one_error_line(capsys) == f"error: {wd / 'config.json'}: expected a JSON object, got list"
    rc = eg.main(["--workdir", str(wd), "--split", "image", "--batch-size", "0"])
    assert rc == 2 and one_error_line(capsys) == "error: --batch-size must be >= 1, got 0"
    rc = ep.main(["--workdir", str(wd), "--scene", str(tmp_path / "s.png"), "--target", str(tmp_path / "t.png"),
                  "--out", str(tmp_path / "o.png")])
    assert rc == 2 and "s.png" in one_error_line(capsys)


# --------------------------------------------------------------------------- the matcher
def test_matcher_cli_edges(tmp_path, capsys):
    from train import matcher as tm
    base = ["--config", "tiny", "--workdir", str(tmp_path / "m"), "--no-progress", "--umd", "none"]
    assert tm.main(base + ["--steps", "0"]) == 2
    assert one_error_line(capsys) == "error: train.steps must be an integer >= 1, got 0"
    assert tm.main(base + ["--set", "optim.lr=abc"]) == 2
    assert "optim.lr must be a number (now 0.01), got 'abc'" in one_error_line(capsys)
    assert tm.main(base + ["--set", "sampler.classes_per_batch=0"]) == 2
    assert one_error_line(capsys) == "error: sampler.classes_per_batch must be an integer >= 2, got 0"
    assert tm.main(base + ["--data", str(tmp_path / "nowhere")]) == 2
    assert one_error_line(capsys) == f"error: --data {tmp_path / 'nowhere'}: no such folder"
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "config.json").write_text("{")
    assert tm.main(base) == 2
    assert one_error_line(capsys).startswith(f"error: {tmp_path / 'm' / 'config.json'}: not valid JSON")
    assert not (tmp_path / "m" / "checkpoints").exists()


def test_the_loop_checks_its_settings_itself():
    """Other trainers (train.segmenter ...) get the same checks through train.loop."""
    bad = {"train": {"steps": 5, "batch_size": 2, "log_every": 0}}
    with pytest.raises(loop.ConfigError, match="train.log_every must be an integer >= 1, got 0"):
        loop.check_train_config(bad)
    with pytest.raises(loop.ConfigError, match="train.max_train_seconds must be None or a positive"):
        loop.check_train_config({"train": {"steps": 5, "batch_size": 2, "max_train_seconds": -1}})
    with pytest.raises(loop.ConfigError, match="optim.momentum must be a number, got 'x'"):
        loop.make_optimizer({"momentum": "x"}, 10)


def test_one_override_parser_for_dicts_and_dataclasses():
    import dataclasses
    from jaxtog import configs

    assert configs.parse_override("a.b=1e-3") == (("a", "b"), 0.001)
    assert configs.parse_override("a.b=(1, 2)") == (("a", "b"), (1, 2))
    assert configs.parse_override("a.b=hello world") == (("a", "b"), "hello world")
    cfg = {"optim": {"lr": 0.1, "steps": 3, "name": "sgd", "flag": False, "clip": None}, "model": {"k": 2}}
    configs.apply_overrides(cfg, ["optim.lr=1", "optim.clip=5", "model.new=(1, 2)"], open_sections=("model",))
    assert cfg["optim"]["lr"] == 1.0 and isinstance(cfg["optim"]["lr"], float) and cfg["optim"]["clip"] == 5
    assert cfg["model"]["new"] == (1, 2)
    for item, msg in [("optim.steps=1.5", "optim.steps must be an integer"),
                      ("optim.flag=1", "optim.flag must be True or False"),
                      ("optim.name=3", "optim.name must be a string"),
                      ("optim=3", "optim must be a dict"),
                      ("optim.lr.x=1", "'lr' is not a section of optim"),
                      ("optim.=1", "section.key=value")]:
        with pytest.raises(configs.ConfigError, match=msg):
            configs.apply_override(cfg, item)
    with pytest.raises(configs.ConfigError, match="model.k must be an integer"):
        configs.apply_override(cfg, "model.k=x", open_sections=("model",))
    with pytest.raises(configs.ConfigError, match="model.z must be a number"):
        configs.apply_override(cfg, "model.z=x", open_sections=("model",), defaults={"model": {"z": 0.5}})

    @dataclasses.dataclass(frozen=True)
    class Physics:
        iterations: int = 6
        size: tuple = (1, 2)

    @dataclasses.dataclass(frozen=True)
    class Trial:
        lift: float = 0.2
        physics: Physics = Physics()

    t = configs.override_dataclass(Trial(), ["lift=0.25", "physics.iterations=3", "physics.size=[3, 4]"],
                                   sections=("physics",))
    assert t == Trial(0.25, Physics(3, (3, 4)))
    with pytest.raises(configs.ConfigError, match="Physics has no field 'iters'"):
        configs.override_dataclass(Trial(), ["physics.iters=3"], sections=("physics",))
    with pytest.raises(configs.ConfigError, match="physics.iterations must be an integer"):
        configs.override_dataclass(Trial(), ["physics.iterations=abc"], sections=("physics",))
    with pytest.raises(configs.ConfigError, match="use FIELD=VALUE or physics.FIELD=VALUE"):
        configs.override_dataclass(Trial(), ["gripper.x=1"], sections=("physics",))
