"""Every ``gce ...`` command printed in README.md, docs/ and the plugin READMEs is exercised.

A command in a fenced code block is collected (``\\`` continuations joined, trailing
``# comments`` dropped) and must have an entry in :data:`PLAN` saying how the suite runs it:

- ``as_is``: run as printed, with ``ROOT`` (a dataset root) and output files pointed at
  temporary paths;
- ``tiny``: run with the one list of tiny-size overrides (:data:`helpers.tiny_recipes.TINY`)
  appended, on the session's SynthCat;
- ``dry_run``: a sweep of many trainings, run with ``--dry-run`` (every grid point validated);
- ``validate``: a long run or one that needs real data, weights or a GPU, validated with
  ``gce config`` on the same recipe and overrides;
- ``elsewhere``: run by the named test;
- ``skip``: not run, with the reason.

A command neither planned nor skipped fails :func:`test_every_documented_command_is_planned`,
and a plan entry whose command no page prints any more fails it too.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from gce.cli import main
from helpers.tiny_recipes import TINY

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]
PAGES += sorted((REPO / "plugins").glob("*/README.md"))
COMMAND = re.compile(r"^(?:\$ )?(?:[A-Z_]+=\S+ )*(gce .*)$")

_LONG = "long run (many trainings on the full demo recipe)"
_BENCH = "a benchmark (minutes to hours); tests/bench/test_bench.py runs gce bench --quick"
_COMPARE = (
    "needs the sweep folders of the commands above; tests/experiments/test_compare.py runs "
    "gce compare on generated runs"
)
_AGPOSE = (
    "needs an official AG-Pose checkpoint and the dataset; tests/delivery/test_agpose_import.py "
    "runs import, test and predict on a random checkpoint in the published format"
)
_TINY_PRESET = (
    "tests/test_recipes_smoke.py runs every shipped recipe with the tiny preset on generated "
    "fixtures"
)
PLAN: dict[str, tuple[str, str]] = {
    # README.md
    "gce fit recipes/housecat.yaml pose.epochs=10 pose.fusion.name=gce_value tracking.wandb=true": (
        "validate",
        "needs HouseCat6D and DINOv2 weights; the recipe runs at tiny size in "
        "tests/test_recipes_smoke.py",
    ),
    "gce fit recipes/synthcat.yaml '~pose.prior' 'pose.prior={name: none}' '~pose.fusion' "
    "'pose.fusion={name: none, feature_dim: 128}'": ("tiny", ""),
    # README.md: the AG-Pose import round trip and the tiny presets
    "gce import-agpose log/housecat6d/ckpt/epoch_150.pt --dataset housecat6d --out "
    "agpose_housecat.pt": (
        "skip",
        _AGPOSE,
    ),
    "gce test agpose_housecat.pt data.root=/data/housecat6d --out results/agpose_housecat": (
        "skip",
        _AGPOSE,
    ),
    "gce import-agpose log/camera_real/ckpt/epoch_30.pt --dataset real275 --out "
    "agpose_real275.pt": (
        "skip",
        _AGPOSE,
    ),
    "gce test agpose_real275.pt data.root=/data/nocs": ("skip", _AGPOSE),
    "gce predict --model agpose_housecat.pt --rgb rgb.png --depth depth.png --intrinsics "
    "K.txt --instances instances.png --labels 1:cup,2:bottle --out poses/": (
        "skip",
        _AGPOSE,
    ),
    "gce fit recipes/synthcat.yaml recipes/tiny.yaml": ("skip", _TINY_PRESET),
    "gce fit recipes/housecat.yaml recipes/tiny.yaml data.root=/data/housecat6d pose.epochs=2": (
        "skip",
        _TINY_PRESET,
    ),
    "gce fit recipes/agpose_housecat.yaml recipes/tiny_baseline.yaml": ("skip", _TINY_PRESET),
    # docs/ablation.md
    "gce sweep recipes/synthcat.yaml data.root=data/synthcat-ablation "
    "data.generate.test_scenes=40 trainer.threads=1 pose.prior.name=none '~pose.fusion' "
    "'pose.fusion={name: none, feature_dim: 128}' --seeds 0,1,2 --jobs 2 --name table2-row0": (
        "dry_run",
        _LONG,
    ),
    "gce sweep recipes/synthcat.yaml data.root=data/synthcat-ablation "
    "data.generate.test_scenes=40 trainer.threads=1 pose.prior.name=instance_geometry,"
    "mean_shape_semantic,mean_shape_geo_semantic,instance_semantic --seeds 0,1,2 --jobs 2 "
    "--name table2-rows1-4": ("dry_run", _LONG),
    "gce compare runs/sweeps/table2-row0 runs/sweeps/table2-rows1-4 --ci --resamples 1000 "
    "--out runs/ablation-table2 --force": ("skip", _COMPARE),
    "gce sweep recipes/synthcat.yaml pose.epochs=20 pose.val_every_n_epochs=5 "
    "pose.prior.name=instance_geometry,mean_shape_semantic,mean_shape_geo_semantic,"
    "instance_semantic --seeds 0,1 --jobs 2 --name ablation-priors": ("dry_run", _LONG),
    "gce sweep recipes/synthcat.yaml pose.epochs=20 pose.val_every_n_epochs=5 "
    "pose.prior.name=none '~pose.fusion' 'pose.fusion={name: none, feature_dim: 128}' "
    "--seeds 0,1 --jobs 2 --name ablation-row0": ("dry_run", _LONG),
    "gce sweep recipes/synthcat.yaml pose.epochs=20 pose.val_every_n_epochs=5 "
    "pose.fusion.name=gce_key,gce_value --seeds 0,1 --jobs 2 --name ablation-tokens-parts": (
        "dry_run",
        _LONG,
    ),
    "gce sweep recipes/synthcat.yaml pose.epochs=20 pose.val_every_n_epochs=5 "
    "'~pose.image_encoder' 'pose.image_encoder={name: vit_demo, image_size: 112}' "
    "pose.prior.semantic_dim=96 pose.fusion.name=gce_key,gce_value --seeds 0,1 --jobs 2 "
    "--name ablation-tokens-vit": ("dry_run", _LONG),
    "gce compare runs/sweeps/ablation-row0 runs/sweeps/ablation-priors --out "
    "runs/ablation/priors": ("skip", _COMPARE),
    "gce compare runs/sweeps/ablation-tokens-parts --out runs/ablation/tokens-parts": (
        "skip",
        _COMPARE,
    ),
    "gce compare runs/sweeps/ablation-tokens-vit --out runs/ablation/tokens-vit": (
        "skip",
        _COMPARE,
    ),
    # docs/datasets.md
    "gce data check ROOT --format housecat6d": ("as_is", ""),
    "gce data check ROOT --deep": ("as_is", ""),
    "gce data stats ROOT": ("as_is", ""),
    "gce data show ROOT --split test --index 0 --out gt.png": ("as_is", ""),
    # docs/experiments.md
    "gce sweep recipes/synthcat.yaml pose.fusion.name=gce_key,gce_value --seeds 0,1": (
        "dry_run",
        _LONG,
    ),
    "gce compare runs/sweeps/synthcat-1a2b3c4d --out results/fusion": ("skip", _COMPARE),
    # docs/performance.md
    "gce bench": ("skip", _BENCH),
    "gce bench --config demo": ("skip", _BENCH),
    "gce bench --config my_recipe.yaml": ("skip", _BENCH + "; my_recipe.yaml is the reader's"),
    "gce bench --device cuda --out docs/benchmarks/bench-paper-h100-DATE.json": (
        "skip",
        "needs a GPU",
    ),
    "gce bench --measures inference,train_step": ("skip", _BENCH),
    "gce bench --profile": ("skip", _BENCH),
    "gce bench --threads 1 --clock cpu": ("skip", _BENCH),
    "gce bench --quick --in-process": ("elsewhere", "tests/bench/test_bench.py"),
    "gce bench --config paper --threads 1 --clock cpu --repeat 1 --in-process --profile "
    "--data-root /tmp/gce-bench-data/synthcat-1096x852 --out "
    "docs/benchmarks/bench-paper-cpu-2026-12-18.json": ("skip", _BENCH),
    "gce bench --config demo --threads 1 --clock cpu --repeat 2 --in-process --profile "
    "--data-root data/synthcat --out docs/benchmarks/bench-demo-cpu-2026-12-18.json": (
        "skip",
        _BENCH,
    ),
    # docs/scale-out.md
    "gce fit recipes/housecat.yaml --print-config": ("as_is", ""),
    "gce fit my_run.yaml": ("skip", "my_run.yaml is the reader's (housecat + trainer/ddp): GPUs"),
    "gce sweep recipes/housecat.yaml 'pose.fusion=key:{name: gce_key},value:{name: gce_value}' "
    "--seeds 0,1,2 --launcher slurm --launcher-config my_cluster.yaml": (
        "elsewhere",
        "tests/experiments/test_sweep_slurm.py",  # submitit's local executor; no cluster here
    ),
    "gce compare runs/sweeps/<name>": ("skip", _COMPARE),
    # docs/plugins.md and plugins/gce-plugin-example/README.md
    "gce plugins --group gce.fusions": ("as_is", ""),
    "gce fit recipes/synthcat.yaml '~pose.point_encoder' 'pose.point_encoder={name: radial_mlp}' "
    "'~pose.fusion' 'pose.fusion={name: semantic_gate}' pose.network.image_feature_dim=80": (
        "elsewhere",
        "tests/test_plugin_guide.py",
    ),
    "gce fit recipes/synthcat.yaml '~pose.fusion' 'pose.fusion={name: gated_pool}'": (
        "tiny",
        "",
    ),
    # docs/evaluation.md, docs/experiments.md, docs/synthcat.md
    "gce evaluate runs/artifacts/pose/<hash>/results --protocol housecat6d --by visibility "
    "[--visibility-bins 0,0.3,0.6,1] --out results/by-visibility": (
        "elsewhere",
        "tests/metrics/test_metrics_visibility.py",
    ),
    'gce compare runs/sweeps/synthcat-1a2b3c4d --ci [--baseline "pose.fusion=gce_key"] '
    "[--resamples 1000] [--ci-level 0.95] [--ci-seed 0] --out results/fusion": (
        "elsewhere",
        "tests/experiments/test_bootstrap.py",
    ),
    "gce data synth --recipe recipes/synthcat.yaml data.root=data/synthcat-ablation "
    "data.generate.test_scenes=40": (
        "skip",
        "generates the ablation's SynthCat (minutes); "
        "tests/data/test_synthcat.py::test_gce_data_synth_recipe_writes_what_fit_would_generate "
        "runs --recipe at tiny size",
    ),
    "gce data synth --out data/synthcat-hard --difficulty hard": (
        "skip",
        "generates a demo-size SynthCat (minutes); tests/data/test_synthcat_difficulty.py "
        "generates every preset at tiny size",
    ),
}


def documented_commands() -> dict[str, str]:
    """Command -> ``page:line`` of its first appearance in a fenced code block."""
    found: dict[str, str] = {}
    for page in PAGES:
        in_block, pending, start = False, "", 0
        for number, line in enumerate(page.read_text().splitlines(), 1):
            text = line.strip()
            if text.startswith("```"):
                in_block, pending = not in_block, ""
                continue
            if not in_block:
                continue
            if pending:
                pending += " " + text.rstrip("\\").strip()
            elif match := COMMAND.match(text):
                pending, start = match[1].rstrip("\\").strip(), number
            else:
                continue
            if text.endswith("\\"):
                continue
            command = re.sub(r"\s+#.*$", "", pending).strip()
            command = re.sub(r"\s+", " ", command)
            found.setdefault(command, f"{page.relative_to(REPO)}:{start}")
            pending = ""
    return found


def test_every_documented_command_is_planned() -> None:
    documented = documented_commands()
    unplanned = {c: where for c, where in documented.items() if c not in PLAN}
    assert unplanned == {}, "add these commands to PLAN (run them, or skip with a reason)"
    stale = sorted(set(PLAN) - set(documented))
    assert stale == [], "these PLAN entries are printed on no page any more"
    for command, (mode, reason) in PLAN.items():
        assert mode in {"as_is", "tiny", "dry_run", "validate", "elsewhere", "skip"}, command
        assert mode in {"as_is", "tiny"} or reason, f"{command}: say why it is not run"
        if mode == "elsewhere":
            assert (REPO / reason).is_file(), f"{command}: {reason} does not exist"


def _argv(command: str, root: Path, out: Path) -> list[str]:
    replace = {"ROOT": str(root), "gt.png": str(out / "gt.png")}
    return [replace.get(word, word) for word in shlex.split(command)[1:]]


RUN = [c for c, (mode, _) in PLAN.items() if mode in {"as_is", "tiny", "dry_run", "validate"}]


@pytest.fixture(scope="module")
def shared_runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One runs folder for the tiny fits: their shape stages are equal, so they train once."""
    return tmp_path_factory.mktemp("documented") / "runs"


@pytest.mark.parametrize("command", RUN)
def test_documented_command_runs(
    command: str, synthcat_root: Path, tmp_path: Path, shared_runs: Path
) -> None:
    mode, _ = PLAN[command]
    if "gated_pool" in command:
        pytest.importorskip("gce_plugin_example")
    argv = _argv(command, synthcat_root, tmp_path)
    runs = f"paths.runs={shared_runs if mode == 'tiny' else tmp_path / 'runs'}"
    if mode == "tiny":
        argv += [*TINY, runs, f"data.root={synthcat_root}", "data.generate=null"]
    elif mode == "dry_run":
        argv = [*argv[:2], runs, *argv[2:], "--dry-run"]
    elif mode == "validate":
        argv = ["config", *argv[1:]]
    assert main(argv) == 0, f"{' '.join(argv)} failed"
