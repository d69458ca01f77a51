"""The paper's grid (benchmarks/paper_grid.py): the dry run lists every run of Tables 1 and 3, the SLURM file indexes
each run once, the data check names the command that provides what is missing, a local grid of 2 tiny runs
completes, skips and resumes, and results_table.py sets a grid's runs beside the paper's Tables 1-3. Then
benchmarks/gpu_check.py --cpu-smoke: the GPU check's code paths, tiny, on the CPU."""
import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import torch

from conftest import NET_TINY, REPO, TINY, assert_clean_error, assert_same_weights

GRID = REPO / "benchmarks" / "paper_grid.py"
# The paper's Table 1 rows and the --env-id each runs as (the Kitchen row: Minari's kitchen-mixed by default).
ROWS = {"pusht": "pusht", "relay-kitchen": "kitchen-mixed", "lift-ph": "lift-ph", "lift-mh": "lift-mh",
        "can-ph": "can-ph", "can-mh": "can-mh", "square-ph": "square-ph", "square-mh": "square-mh",
        "transport-ph": "transport-ph", "toolhang-ph": "tool_hang-ph"}
FAMILY = {"pusht": "pusht", "kitchen-mixed": "kitchen"}
SCRIPTS = {"pusht": ("dit1dlnet_pusht", "diffusion_policy_unet", "diffusion_bc"),
           "robomimic": ("dit1dlnet_robomimic", "diffusion_policy_unet_robomimic", "diffusion_bc_robomimic"),
           "kitchen": ("dit1dlnet_kitchen", "diffusion_policy_unet_kitchen", "diffusion_bc_kitchen")}
# Table 3: the ablation flags of the dit1dlnet_* scripts, on its 7 task columns.
ABLATIONS = {"only_dit": ["--no-cnn-decoder"], "only_cnn": ["--no-dit-blocks"], "film_shift": ["--film-shift"],
             "single_residual": ["--residual", "single"], "no_residual": ["--residual", "none"]}
TABLE3 = ("pusht", "relay-kitchen", "lift-ph", "can-ph", "square-ph", "transport-ph", "toolhang-ph")
ABLATION_FLAGS = {"--no-cnn-decoder", "--no-dit-blocks", "--film-shift", "--residual"}


def grid(args: list, timeout: int = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(GRID), *map(str, args)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def parse(line: str) -> dict:
    """A command line -> its script's stem and its flags (each flag's values joined by spaces)."""
    tokens = shlex.split(line)
    assert tokens[0] == "python", line
    flags, key = {}, None
    for token in tokens[2:]:
        if token.startswith("--"):
            key = token
            assert key not in flags, f"{key} twice in {line}"
            flags[key] = ""
        else:
            flags[key] = (flags[key] + " " + token).strip()
    return {"script": Path(tokens[1]).stem, "flags": flags}


def test_the_dry_run_lists_every_table_1_row_method_and_seed_and_every_table_3_variant(tmp_path):
    proc = grid(["--dry-run", "--workdir", tmp_path])
    assert proc.returncode == 0, proc.stderr
    commands = [parse(line) for line in proc.stdout.splitlines()]
    assert len(commands) == 10 * 3 * 3 + 5 * 7 * 3 and "195 runs: 195 to start" in proc.stderr
    for command in commands:
        assert "--save-model" in command["flags"] and "--resume" not in command["flags"]
    seen = {(c["script"], c["flags"]["--env-id"], c["flags"]["--seed"], c["flags"]["--exp-name"],
             tuple(sorted((k, v) for k, v in c["flags"].items() if k in ABLATION_FLAGS))) for c in commands}
    assert len(seen) == len(commands)  # no run twice
    for row, env_id in ROWS.items():
        for script in SCRIPTS[FAMILY.get(env_id, "robomimic")]:
            for seed in "012":
                assert (script, env_id, seed, script, ()) in seen, (row, script, seed)
    for variant, flags in ABLATIONS.items():
        script_of = {"pusht": "dit1dlnet_pusht", "kitchen-mixed": "dit1dlnet_kitchen"}
        for row in TABLE3:
            env_id = ROWS[row]
            script = script_of.get(env_id, "dit1dlnet_robomimic")
            for seed in "012":
                ablation = ((flags[0], " ".join(flags[1:])),)
                assert (script, env_id, seed, f"{script}_{variant}", ablation) in seen, (variant, row, seed)
    # --filter selects tables, rows, methods and seeds
    for terms, count in ((["table=2"], 9), (["table=3"], 6 * 7 * 3), (["table=1", "method=dbc"], 30),
                         (["row=square-ph", "method=unet", "seed=1"], 1), (["variant=film_shift", "seed=0,2"], 14)):
        proc = grid(["--dry-run", "--workdir", tmp_path, "--filter", *terms])
        assert proc.returncode == 0 and len(proc.stdout.splitlines()) == count, (terms, proc.stderr)
    [line] = grid(["--dry-run", "--workdir", tmp_path, "--filter", "row=square-ph", "method=unet", "seed=1"]
                  ).stdout.splitlines()
    assert parse(line)["script"] == "diffusion_policy_unet_robomimic"
    assert_clean_error(grid(["--dry-run", "--filter", "row=square"]), "--filter row=square", "square-ph")
    assert_clean_error(grid(["--dry-run", "--filter", "colour=red"]), "--filter colour=red", "table, row")
    assert_clean_error(grid(["--workdir", tmp_path]), "pass one of --dry-run")
    # the CPU recipes: the flags of benchmarks/*_cpu_recipe*.sh, their exp_names, Kitchen on kitchen-complete
    proc = grid(["--dry-run", "--recipe", "cpu", "--workdir", tmp_path, "--filter", "table=3", "seed=0"])
    commands = [parse(line) for line in proc.stdout.splitlines()]
    pusht = next(c for c in commands if c["flags"]["--exp-name"] == "dit1dlnet_pusht_cpu_only_cnn")
    assert pusht["flags"]["--d-model"] == "128" and pusht["flags"]["--total-steps"] == "50000"
    assert "--no-dit-blocks" in pusht["flags"]
    assert {c["flags"]["--env-id"] for c in commands if c["script"] == "dit1dlnet_kitchen"} == {"kitchen-complete"}


def test_the_slurm_file_is_valid_bash_and_indexes_each_run_once(tmp_path):
    path = tmp_path / "grid.sbatch"
    proc = grid(["--slurm", path, "--workdir", tmp_path, "--skip-data-check", "--sbatch=--partition=gpu", "--",
                 "--amp", "bf16"])
    assert proc.returncode == 0, proc.stderr
    text = path.read_text()
    assert subprocess.run(["bash", "-n", str(path)], capture_output=True).returncode == 0
    assert "#SBATCH --array=0-194\n" in text and "#SBATCH --gres=gpu:1\n" in text
    assert "#SBATCH --partition=gpu\n" in text
    labels = re.findall(r"^  (\d+)\) exec ", text, flags=re.M)
    assert sorted(map(int, labels)) == list(range(195))
    executed = re.findall(r"--exec (\S+) -- --amp bf16 ;;$", text, flags=re.M)
    dry = [parse(line)["flags"] for line in grid(["--dry-run", "--workdir", tmp_path]).stdout.splitlines()]
    assert sorted(executed) == sorted(f"{f['--env-id']}__{f['--exp-name']}__{f['--seed']}" for f in dry)
    assert len(set(executed)) == 195
    # a task runs its one run: an id outside the grid is one clean error
    assert_clean_error(grid(["--exec", "pusht__nothing__0", "--workdir", tmp_path]), "--exec pusht__nothing__0")


def test_missing_data_is_named_with_the_command_that_provides_it(tmp_path):
    missing = tmp_path / "nowhere" / "low_dim_v15.hdf5"
    select = ["--workdir", tmp_path, "--offline", "--filter", "row=square-mh", "method=dit1dlnet", "seed=0", "--",
              "--dataset-path", missing]
    proc = grid(["--check-data", *select])
    assert proc.returncode == 0, proc.stderr
    assert f"python scripts/generate_robomimic_demos.py --task square --quality mh --num-demos 200 --out {missing}" \
        in proc.stdout and proc.stdout.startswith(f"cd {REPO}\n")
    assert "MISSING" in proc.stderr
    # launching refuses before anything starts
    error = assert_clean_error(grid(["--local", "--gpus", "cpu", *select[:-3], "--", "--dataset-path", missing]),
                               "the data of square-mh", "missing")
    assert "--skip-data-check" in error
    assert not (tmp_path / "runs").exists()


def test_a_local_grid_of_two_tiny_runs_completes_then_skips_then_resumes(pusht_zarr, tmp_path):
    # the tests' tiny flags, and three of them replaced after `--` (one episode of 8 steps)
    tiny = [*TINY, *NET_TINY["dit1dlnet_pusht"], "--dataset-path", pusht_zarr, "--no-cuda", "--keep-checkpoints",
            "--eval-episodes", "1", "--num-envs", "1", "--max-episode-steps", "8"]
    local = ["--local", "--gpus", "cpu", "--workdir", tmp_path, "--filter", "table=1", "row=pusht",
             "method=dit1dlnet", "seed=0,1", "--", *tiny]
    proc = grid(local, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "grid: 2 finished, 0 already complete, 0 failed" in proc.stdout
    folders = {int(p.name.split("__")[2]): p for p in (tmp_path / "runs").iterdir()}
    assert sorted(folders) == [0, 1]
    for seed, folder in folders.items():
        assert folder.name.startswith(f"pusht__dit1dlnet_pusht__{seed}__")
        report = json.loads((folder / "eval.json").read_text())
        assert [e["step"] for e in report["evaluations"]] == [2, 4]
        assert len(report["evaluations"][0]["scores"]) == 1  # --eval-episodes 1 replaced the tests' 2
    log = (tmp_path / "logs" / "pusht__dit1dlnet_pusht__0.log").read_text()
    assert "--seed 0 --save-model" in log and log.count("--eval-episodes") == 1
    # again: both are complete and skipped
    proc = grid(local, timeout=120)
    assert proc.returncode == 0 and "grid: 0 finished, 2 already complete, 0 failed" in proc.stdout, proc.stdout
    assert len(list((tmp_path / "runs").iterdir())) == 2
    # seed 1 "interrupted" after its first evaluation: its checkpoint and eval.json as they were at step 2
    seed1 = folders[1]
    final = torch.load(seed1 / "checkpoint.pt", weights_only=False)
    shutil.copyfile(seed1 / "checkpoint_2.pt", seed1 / "checkpoint.pt")
    report = json.loads((seed1 / "eval.json").read_text())
    report["evaluations"] = report["evaluations"][:1]
    (seed1 / "eval.json").write_text(json.dumps(report))
    [line] = grid(["--dry-run", *local[3:]]).stdout.splitlines()  # seed 0 is complete: not listed
    assert parse(line)["flags"]["--resume"] == str(seed1 / "checkpoint.pt")
    proc = grid(local, timeout=600)
    assert proc.returncode == 0 and "grid: 1 finished, 1 already complete, 0 failed" in proc.stdout, proc.stdout
    assert f"resumed {seed1 / 'checkpoint.pt'} at step 2" in (tmp_path / "logs" /
                                                              "pusht__dit1dlnet_pusht__1.log").read_text()
    assert [e["step"] for e in json.loads((seed1 / "eval.json").read_text())["evaluations"]] == [2, 4]
    assert_same_weights(final, torch.load(seed1 / "checkpoint.pt", weights_only=False))
    assert len(list((tmp_path / "runs").iterdir())) == 2
    # Table 1 from the grid's runs folder: each seed once (a stale restart and an evaluate_checkpoint.py run, whose
    # folder ends in __eval, left out)
    stale = tmp_path / "runs" / "pusht__dit1dlnet_pusht__0__1"
    stale.mkdir()
    (stale / "eval.json").write_text(json.dumps({"evaluations": [{"step": 2, "score": 0.0, "success_rate": 0.0}]}))
    shutil.copytree(folders[0], tmp_path / "runs" / f"{folders[0].name}__eval")
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "results_table.py"), str(tmp_path / "runs")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"^\| pusht \| DiT1dLnet \| dit1dlnet_pusht \| 0, 1 \| .* \| 1\.000 / 1\.000 \|$", proc.stdout,
                     flags=re.M), proc.stdout
    assert "| pusht | dit1dlnet_pusht | 0, 1 |" in proc.stdout


def test_results_table_sets_the_grid_runs_beside_the_papers_tables(tmp_path):
    """Hand-made eval.json files named as the grid names its runs, in one runs folder."""
    def write(name, scores, ps=None):
        (tmp_path / name).mkdir()
        evaluations = [{"step": 10 * (i + 1), "score": s, "success_rate": s,
                        **({f"p{j + 1}": p for j, p in enumerate(ps[i])} if ps else {})} for i, s in enumerate(scores)]
        (tmp_path / name / "eval.json").write_text(json.dumps({"evaluations": evaluations}))

    write("lift-ph__dit1dlnet_robomimic__0__1", [0.5, 0.9])
    write("lift-ph__dit1dlnet_robomimic__1__2", [0.9, 0.7])
    write("square-ph__dit1dlnet_robomimic__0__3", [0.4, 0.6])
    write("square-ph__dit1dlnet_robomimic_only_dit__0__4", [0.2, 0.3])
    write("kitchen-mixed__diffusion_bc_kitchen__0__5", [0.5, 0.75], ps=[[1, 0.5, 0.5, 0], [1, 1, 0.5, 0.5]])
    write("lift-ph__evidence_x__0__6", [1.0])
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "results_table.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    # Table 1: LAST (0.9, 0.7) and MAX (0.9, 0.9) over two seeds, the paper's 1.000 / 1.000
    assert "| lift-ph | DiT1dLnet | dit1dlnet_robomimic | 0, 1 | 0.800 ± 0.141 | 0.900 ± 0.000 | " \
        "1.000 / 1.000 |" in out
    assert "| relay-kitchen | DiffusionBC | diffusion_bc_kitchen | 0 | 0.750 ± 0.000 | 0.750 ± 0.000 | " \
        "0.811 / 0.892 |" in out
    # the average over the tasks it has, beside the paper's over the same tasks: (0.8 + 0.6) / 2, (0.9 + 0.6) / 2
    assert "| average of 2 of 10 tasks | DiT1dLnet | paper recipe | | 0.700 | 0.750 | 0.972 / 0.992 |" in out
    # Table 2: MAX of each p on its own
    assert "| DiffusionBC | kitchen-mixed | diffusion_bc_kitchen | 0 | 1.000 ± 0.000 (1.000) | " \
        "1.000 ± 0.000 (0.983) | 0.500 ± 0.000 (0.761) | 0.500 ± 0.000 (0.552) |" in out
    # Table 3: the full model is Table 1's DiT1dLnet
    assert "| Full model | square-ph | dit1dlnet_robomimic | 0 | 0.600 ± 0.000 | 0.983 |" in out
    assert "| Only DiT | square-ph | dit1dlnet_robomimic_only_dit | 0 | 0.300 ± 0.000 | 0.968 |" in out
    assert "evidence_x" not in out.split("Table 1:")[1]  # not a grid run: only in the general table


def test_gpu_check_cpu_smoke(tmp_path):
    out = tmp_path / "report"
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "gpu_check.py"), "--cpu-smoke", "--out",
                           str(out)], cwd=tmp_path, capture_output=True, text=True, timeout=1500)
    report = json.loads((out / "report.json").read_text())
    failed = {c["name"]: c.get("log_tail") for c in report["checks"] if not c["ok"]}
    assert proc.returncode == 0 and not failed, (failed, proc.stdout[-3000:], proc.stderr[-3000:])
    names = {c["name"] for c in report["checks"]}
    assert {script for scripts in SCRIPTS.values() for script in scripts} <= names
    assert {"dit1dlnet_pusht --resume", "evaluate_checkpoint.py dit1dlnet_pusht", "dit1dlnet_pusht --amp bf16",
            "dit1dlnet_pusht --compile", "model_size_latency (Table 4)"} <= names
    runs = [c for c in report["checks"] if c.get("run_dir")]
    assert all(c.get("device", "cpu") == "cpu" for c in runs)
    resumed = next(c for c in report["checks"] if c["name"] == "dit1dlnet_pusht --resume")
    assert "identical" in resumed["note"]
    assert set(report["table4"]["rows"]) == {"DiT1dLnet", "UNet (Chi)", "DiffusionBC (MLP sieve)"}
    totals = report["projection"]["totals"]["whole grid"]
    assert totals["runs"] == totals["costed"] == 195 and totals["gpu_hours"] > 0
    assert "**All checks passed.**" in (out / "report.md").read_text()
