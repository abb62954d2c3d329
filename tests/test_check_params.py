"""The shared params schema (motionhint.shared_params) and ``motionhint check-params`` over every profile."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from motionhint.cli import main as cli_main
from motionhint.config import PARAMS_LOG_ENV, _RECORDERS, load_params
from motionhint.errors import ParamsError
from motionhint.shared_params import shared_params

ROOT = Path(__file__).resolve().parents[1]
PROFILES = ["default", "smoke", "paper", "study"]


@pytest.mark.parametrize("profile", PROFILES)
def test_every_profile_is_valid(profile, capsys):
    assert cli_main(["check-params", "--params", str(ROOT / "params.yaml"), "--profile", profile]) == 0
    out = capsys.readouterr().out
    assert f"with profile '{profile}': valid (13 sections: ablations, dataset, device, evaluate, finetune" in out


def test_the_profiles_folder_has_no_other_profile():
    """A new profile gets its line in PROFILES above (and so its check)."""
    found = {p.stem for p in (ROOT / "profiles").iterdir() if p.is_dir() or p.suffix == ".yaml"} | {"default"}
    assert found == set(PROFILES)


def _project(tmp_path: Path, edit=None, profile: dict[str, str] | None = None) -> Path:
    """A copy of params.yaml (edited) and, optionally, a profile ``bad`` of the given files."""
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    if edit:
        edit(params)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    for name, text in (profile or {}).items():
        (tmp_path / "profiles" / "bad").mkdir(parents=True, exist_ok=True)
        (tmp_path / "profiles" / "bad" / name).write_text(text)
    return tmp_path / "params.yaml"


@pytest.mark.parametrize("edit,message", [
    (lambda p: p["dataset"].update(rooot="x"),
     "dataset: unknown key 'rooot' (known: intrinsics, root, split_file, test_sequences, train_sequences)"),
    (lambda p: p["report"].update(tabels={}),
     "report: unknown key 'tabels' (known: finetune_metrics_dir, metrics_dir, out, profile, tables)"),
    (lambda p: p.update(seed=-1), "seed: expected a non-negative integer, got -1"),
    (lambda p: p.update(device="gpu"), "device: expected auto, cpu, cuda, cuda:N or mps, got 'gpu'"),
    (lambda p: p.update(num_threads="4"), "num_threads: expected an integer, got '4'"),
    (lambda p: p["dataset"].update(test_sequences=["09", "09"]), "dataset.test_sequences: sequences must be distinct"),
    (lambda p: p.update(evaluat={}), "unknown top-level section 'evaluat'"),
    (lambda p: p["ablations"]["monodepth2-unpaired"].update(treshold=0.5),
     "ablations.monodepth2-unpaired: unknown key 'treshold'"),
    (lambda p: p["tracking"].update(url=""), "tracking: unknown key 'url' (known: experiment, uri)"),
], ids=["dataset", "report", "seed", "device", "num_threads", "sequences", "section", "ablation", "tracking"])
def test_a_bad_key_is_named(tmp_path, capsys, edit, message):
    params = _project(tmp_path, edit)
    assert cli_main(["check-params", "--params", str(params)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: params.yaml: ") and message in err, err


def test_a_bad_key_in_a_profile_names_the_profile(tmp_path, capsys):
    params = _project(tmp_path, profile={"finetune.yaml": "finetune:\n  train: {learning_rate: 0.1}\n"})
    assert cli_main(["check-params", "--params", str(params)]) == 0          # params.yaml alone is fine
    capsys.readouterr()
    assert cli_main(["check-params", "--params", str(params), "--profile", "bad"]) == 2
    err = capsys.readouterr().err
    assert "finetune.train: unknown key 'learning_rate'" in err and \
        "(profile 'bad': profiles/bad/finetune.yaml merged over it)" in err, err
    assert cli_main(["check-params", "--params", str(params), "--profile", "nothere"]) == 2
    assert "unknown profile 'nothere'" in capsys.readouterr().err


def test_the_profiles_are_merged_in_memory_only(tmp_path):
    params = _project(tmp_path)
    shutil.copytree(ROOT / "profiles", tmp_path / "profiles")
    before = params.read_bytes()
    assert cli_main(["check-params", "--params", str(params), "--profile", "smoke"]) == 0
    assert params.read_bytes() == before


def test_a_stage_reads_only_the_shared_keys_it_asks_for(tmp_path, monkeypatch):
    """What tests/test_params_recording.py records: a key not asked for is not read (nor its default used), an
    unknown key is found all the same, a missing key asked for is an error."""
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({"seed": 3, "device": "cpu", "num_threads": 1,
                                    "dataset": {"root": "data/x", "train_sequences": ["00"], "test_sequences": ["09"]},
                                    "report": {"out": "r", "tables": {"t": ["a"]}}}))
    monkeypatch.setenv(PARAMS_LOG_ENV, str(tmp_path / "keys.jsonl"))
    params = load_params(path)
    shared = shared_params(params, "device", "dataset.root", "dataset.train_sequences")
    recorder = _RECORDERS[(str(tmp_path / "keys.jsonl"), str(path))]
    assert recorder.keys == {"device", "dataset.root", "dataset.train_sequences"}
    assert (shared.device, shared.dataset.root, shared.dataset.train_sequences) == ("cpu", "data/x", ["00"])
    assert shared.dataset.test_sequences is None and shared.seed == 0        # not read: the schema's default
    whole = shared_params(params, "dataset", "report")
    assert whole.dataset.test_sequences == ["09"] and whole.report.tables == {"t": ["a"]}
    assert whole.report.metrics_dir == "metrics/eval"
    with pytest.raises(ParamsError, match="dataset: unknown key 'rot'"):
        shared_params({"dataset": {"rot": "x"}}, "dataset.train_sequences")
    with pytest.raises(ParamsError, match="dataset: missing required key 'root'"):
        shared_params({"dataset": {}}, "dataset.root")
    with pytest.raises(ValueError, match="not a shared params key"):
        shared_params(params, "finetune")
