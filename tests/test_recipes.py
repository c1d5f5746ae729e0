"""Subprocess smoke tests of every recipe script with tiny overrides (TorchRL's sota-implementations style).

Each run uses the recipe's ``smoke`` preset (2 short demonstrations, 3 training steps, two short
evaluation episodes per row, AdaOL and the DiffusionActor row included) in a temporary output folder and checks what the script promises: a results
table on stdout, the markdown/JSON results, a checkpoint with the trained step, and that
``resume=true`` continues from that checkpoint.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, tmp_path: Path, *overrides: str, timeout: int = 240) -> str:
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
               PYTHONPATH=str(ROOT))
    cmd = [sys.executable, str(ROOT / script), "preset=smoke", f"output_dir={tmp_path / 'out'}",
           f"results_dir={tmp_path / 'results'}", "num_threads=1", *overrides]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(cmd)}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


def _checkpoint_step(tmp_path: Path) -> int:
    from awp_rl.checkpoint import read_checkpoint

    return read_checkpoint(tmp_path / "out" / "checkpoints" / "last.pt")["extra"]["step"]


@pytest.mark.parametrize("recipe", ["pusht", "contact"])
def test_main_end_to_end_and_resume(recipe, tmp_path):
    out = _run(f"recipes/{recipe}/main.py", tmp_path)
    assert "| method |" in out and "| AWP |" in out and "| random |" in out, out[-2000:]
    results = json.loads((tmp_path / "results" / "smoke.json").read_text())
    methods = {row["method"] for row in results["rows"]}
    assert {"AWP", "AWP(ol)", "random", "DiffusionActor (low-dim)"} <= methods
    assert all(row["n_episodes"] == 2 for row in results["rows"])
    adaol = [row for row in results["rows"] if row["method"] == "AWP(ol)"]
    assert all(row["info"]["summary"]["adapt"]["updates"] > 0 for row in adaol)  # it adapted online
    assert (tmp_path / "results" / "smoke.md").read_text().startswith("#")
    assert _checkpoint_step(tmp_path) == 3
    assert not list((tmp_path / "out").glob("eval_partial*"))  # the report holds every cell
    grid = (tmp_path / "results" / "smoke_imagination.png").read_bytes()  # real vs imagined frames
    assert grid.startswith(b"\x89PNG")
    assert (tmp_path / "out" / "logs" / "train" / "scalars" / "train" / "loss.csv").is_file()
    # resume with more steps: continues from step 3 (demos reused, no new collection)
    out = _run(f"recipes/{recipe}/main.py", tmp_path, "resume=true", "train.steps=4", "eval.random_baseline=false",
               "eval.adaol.enabled=false", "baselines.diffusion_actor.enabled=false")
    assert "resumed from step 3" in out
    assert _checkpoint_step(tmp_path) == 4
    rows = (tmp_path / "out" / "logs" / "train" / "scalars" / "train" / "loss.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == [1, 2, 3, 4]


def test_table_merges_ablation_rows_and_split_evaluations(tmp_path):
    """table.py: an ablation run's AWP row under its label, the cells of an evaluation split over
    processes under the main run's label; other seeds, a doubled cell or a missing row are errors."""
    import importlib.util

    from awp_rl.evaluation import EpisodeRecord, EvalResult, SuiteRow
    from awp_rl.results import write_results

    spec = importlib.util.spec_from_file_location("pusht_table", ROOT / "recipes" / "pusht" / "table.py")
    table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(table)

    def row(method, domain, score, seeds=(0, 1)):
        return SuiteRow(method, domain, EvalResult.from_episodes([EpisodeRecord(s, score, False, 1) for s in seeds], 0.0))

    write_results([row("AWP", "original", 0.5), row("AWP(ol)", "original", 0.6)], tmp_path, name="main")
    write_results([row("AWP", "light", 0.4), row("AWP(ol)", "light", 0.3)], tmp_path, name="split")
    write_results([row("AWP", "original", 0.2)], tmp_path, name="abl")
    write_results([row("AWP", "original", 0.2, seeds=(0, 2))], tmp_path, name="other_seeds")

    rows, meta = table.merge(tmp_path, "main", [("split", "AWP", "AWP"), ("split", "AWP(ol)", "AWP(ol)"),
                                                ("abl", "AWP", "w/o world model")])
    cells = {(r.method, r.domain): r.result.score for r in rows}
    assert cells == {("AWP", "original"): 0.5, ("AWP(ol)", "original"): 0.6, ("AWP", "light"): 0.4,
                     ("AWP(ol)", "light"): 0.3, ("w/o world model", "original"): 0.2}
    assert meta["runs"]["abl:AWP"] == "w/o world model"
    with pytest.raises(ValueError, match="other seeds"):
        table.merge(tmp_path, "main", [("other_seeds", "AWP", "x")])
    with pytest.raises(ValueError, match="already has"):
        table.merge(tmp_path, "main", [("abl", "AWP", "AWP")])
    with pytest.raises(ValueError, match="no 'random' row"):
        table.merge(tmp_path, "main", [("abl", "random", "random")])


def test_state_probe_smoke(tmp_path):
    """state_probe.py trains its flow MLP on a recipe's demos and prints a score; a radians probe of
    demos holding cos, sin is refused by name."""
    from awp_rl.builders import make_dataset

    env = {"name": "pusht", "image_size": 16, "max_steps": 6, "obs_keys": ["state"], "block_pose_in_state": True}
    for angle in ("radians", "cos_sin"):
        make_dataset({"output_dir": str(tmp_path / angle), "data": {"n_episodes": 2}, "env": {**env, "block_angle": angle},
                      "model": {"horizons": {"history": 1}}}, progress=False)
    script = str(ROOT / "recipes" / "pusht" / "state_probe.py")
    quick = ["--steps", "3", "--batch", "4", "--seeds", "2", "--max-steps", "5", "--horizon", "4", "--n-action", "2"]
    for angle in ("radians", "cos_sin"):
        proc = subprocess.run([sys.executable, script, str(tmp_path / "radians" / "demos"), "--angle", angle, *quick],
                              capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert f"angle {angle}: 12 windows, 12 samples" in proc.stdout and "on 2 seeds" in proc.stdout, proc.stdout
    proc = subprocess.run([sys.executable, script, str(tmp_path / "cos_sin" / "demos"), "--angle", "radians", *quick],
                          capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode != 0 and "env.block_angle=radians" in proc.stderr
    proc = subprocess.run([sys.executable, script, str(tmp_path / "cos_sin" / "demos"), "--actions", "relative",
                           "--history", "2", *quick],
                          capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 0 and "(actions relative, history 2)" in proc.stdout, proc.stderr[-2000:]


def test_state_probe_windows_code_relative_actions_and_history(tmp_path):
    """The probe's relative action code inverts exactly, its targets span [-1, 1], and the history input
    holds the previous state (the first one repeated at an episode's start)."""
    import importlib.util

    from awp_rl.builders import make_dataset

    spec = importlib.util.spec_from_file_location("state_probe", ROOT / "recipes" / "pusht" / "state_probe.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    env = {"name": "pusht", "image_size": 16, "max_steps": 8, "obs_keys": ["state"], "block_pose_in_state": True}
    storage = make_dataset({"output_dir": str(tmp_path), "data": {"n_episodes": 2}, "env": env,
                            "model": {"horizons": {"history": 1}}}, progress=False)
    obs, chunks, code = probe.windows(storage, 4, "cos_sin", "relative", history=2)
    assert obs.shape == (16, 12) and chunks.shape == (16, 8)
    assert torch.allclose(chunks.amin(0).view(-1, 2).amin(0), torch.tensor([-1.0, -1.0]))
    assert torch.allclose(chunks.amax(0).view(-1, 2).amax(0), torch.tensor([1.0, 1.0]))
    td = storage[:]
    state, action = td["state"].double().numpy(), td["action"].double().numpy()
    assert torch.equal(obs[0, :6], obs[0, 6:]) and torch.equal(obs[8, :6], obs[8, 6:])  # episode starts
    assert torch.equal(obs[1, 6:], obs[0, :6]) and not torch.equal(obs[1, 6:], obs[1, :6])
    decoded = code.decode(chunks.double().numpy(), state[:, :2])
    assert np.allclose(decoded[:, 0], action, atol=1e-3)  # the chunk's first target is the step's action
    absolute = probe.windows(storage, 4, "cos_sin")[1]
    assert torch.allclose(absolute[:, :2], torch.tensor(action / 256 - 1, dtype=torch.float32))


def _load_table():
    import importlib.util

    spec = importlib.util.spec_from_file_location("pusht_table", ROOT / "recipes" / "pusht" / "table.py")
    table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(table)
    return table


def test_table_refuses_rows_of_another_evaluation_protocol(tmp_path):
    """table.merge refuses a row evaluated with another max_steps, n_action_steps or eval.score_key
    (naming run, field and both values); other num_steps / num_envs, the random row's None and older
    files that lack a field still merge."""
    from awp_rl.evaluation import EpisodeRecord, EvalResult, SuiteRow
    from awp_rl.results import write_results

    table = _load_table()

    def row(method="AWP", domain="original", **info):
        return SuiteRow(method, domain, EvalResult.from_episodes([EpisodeRecord(s, 0.5, False, 1) for s in (0, 1)],
                                                                 0.0, **info))

    proto = dict(max_steps=300, n_action_steps=8, num_envs=10, num_steps=10)
    config = {"config": {"env": {"name": "pusht"}, "eval": {"score_key": None}}}
    write_results([row(**proto), row("random", max_steps=300, n_action_steps=None, num_envs=10)], tmp_path,
                  name="main", meta=config)
    write_results([row(**dict(proto, max_steps=200))], tmp_path, name="short", meta=config)
    write_results([row(**dict(proto, n_action_steps=4))], tmp_path, name="chunk4", meta=config)
    write_results([row(**proto)], tmp_path, name="coverage",
                  meta={"config": {"env": {"name": "pusht"}, "eval": {"score_key": "coverage"}}})
    write_results([row("AWP (2 steps)", **dict(proto, num_steps=2, num_envs=1))], tmp_path, name="steps", meta=config)
    write_results([row()], tmp_path, name="old")  # no info fields, no config: an older file
    write_results([row("random", max_steps=300, n_action_steps=None)], tmp_path, name="rand", meta=config)

    with pytest.raises(ValueError, match=r"'short'.*max_steps=200.*300"):
        table.merge(tmp_path, "main", [("short", "AWP", "x")])
    with pytest.raises(ValueError, match=r"'chunk4'.*n_action_steps=4.*8"):
        table.merge(tmp_path, "main", [("chunk4", "AWP", "x")])
    with pytest.raises(ValueError, match=r"'coverage'.*score_key='coverage'.*None"):
        table.merge(tmp_path, "main", [("coverage", "AWP", "x")])
    with pytest.raises(ValueError, match=r"'short'.*max_steps=200"):  # main recording nothing: the first row sets it
        table.merge(tmp_path, "old", [("steps", "AWP (2 steps)", "a"), ("short", "AWP", "b")])
    rows, _ = table.merge(tmp_path, "main", [("steps", "AWP (2 steps)", "AWP (2 steps)"), ("old", "AWP", "old"),
                                             ("rand", "random", "random 2")])
    assert {r.method for r in rows} == {"AWP", "random", "AWP (2 steps)", "old", "random 2"}


def test_table_score_wording_follows_the_recorded_task(tmp_path, monkeypatch, capsys):
    """table.py words the caption's score from the main run's recorded task (config env.name, else
    eval.score_key), not from the results folder's name; the folder name only for files without either."""
    from awp_rl.evaluation import EpisodeRecord, EvalResult, SuiteRow
    from awp_rl.results import CONTACT_SCORE_TEXT, PUSHT_SCORE_TEXT, write_results

    table = _load_table()
    row = SuiteRow("AWP", "original", EvalResult.from_episodes([EpisodeRecord(0, 0.5, False, 1)], 0.0))
    cases = {"runs": ({"config": {"env": {"name": "contact"}, "eval": {"score_key": "coverage"}}}, CONTACT_SCORE_TEXT),
             "contact": ({"config": {"env": {"name": "pusht"}, "eval": {"score_key": None}}}, PUSHT_SCORE_TEXT),
             "keyed": ({"config": {"eval": {"score_key": "coverage"}}}, CONTACT_SCORE_TEXT),
             "older": ({}, PUSHT_SCORE_TEXT)}
    for folder, (meta, text) in cases.items():
        write_results([row], tmp_path / folder, name="main", meta=meta)
        monkeypatch.setattr(sys, "argv", ["table.py", "main", "--results-dir", str(tmp_path / folder), "--out", "t"])
        table.main()
        assert text in (tmp_path / folder / "t.md").read_text(), folder
    capsys.readouterr()
