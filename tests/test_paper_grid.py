"""The paper's grid (benchmarks/paper_grid.py): the dry run lists every run of Tables 1 and 3, the SLURM file indexes
each run once, the data check names the command that provides what is missing, a local grid of 2 tiny runs
completes, skips and resumes, --exec and --local lock each run, pass SIGTERM and SIGUSR1 on to it and requeue or
report it as preempted, a run that wants a GPU is refused on the CPU unless asked, and results_table.py sets a grid's
runs beside the paper's Tables 1-3.
Then benchmarks/gpu_check.py --cpu-smoke: the GPU check's code paths, tiny, on the CPU."""
import fcntl
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from conftest import NET_TINY, REPO, TINY, assert_clean_error, assert_same_weights, load_script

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
    # preemption: USR1 to the batch shell (which execs --exec) 180 s before the time limit, requeue, one log a task
    for line in ("--mem=16G", "--signal=B:USR1@180", "--requeue", "--open-mode=append"):
        assert f"#SBATCH {line}\n" in text, line
    labels = re.findall(r"^  (\d+)\) exec ", text, flags=re.M)
    assert sorted(map(int, labels)) == list(range(195))
    executed = re.findall(r"--exec (\S+) -- --amp bf16 ;;$", text, flags=re.M)
    dry = [parse(line)["flags"] for line in grid(["--dry-run", "--workdir", tmp_path]).stdout.splitlines()]
    assert sorted(executed) == sorted(f"{f['--env-id']}__{f['--exp-name']}__{f['--seed']}" for f in dry)
    assert len(set(executed)) == 195
    # a task runs its one run: an id outside the grid is one clean error
    assert_clean_error(grid(["--exec", "pusht__nothing__0", "--workdir", tmp_path]), "--exec pusht__nothing__0")
    proc = grid(["--slurm", path, "--workdir", tmp_path, "--skip-data-check", "--slurm-mem", "32G",
                 "--slurm-signal-s", "600", "--allow-cpu", "--filter", "row=pusht"])
    text = path.read_text()
    assert proc.returncode == 0 and "#SBATCH --mem=32G\n" in text and "#SBATCH --signal=B:USR1@600\n" in text
    assert len(re.findall(r" --allow-cpu --exec \S+ ;;$", text, flags=re.M)) == 3 * 3 + 5 * 3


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
    folders = {int(p.name.split("__")[2]): p for p in (tmp_path / "runs").iterdir() if p.is_dir()}
    assert sorted(folders) == [0, 1]
    locks = sorted(p.name for p in (tmp_path / "runs").iterdir() if not p.is_dir())
    assert locks == ["pusht__dit1dlnet_pusht__0.lock", "pusht__dit1dlnet_pusht__1.lock"]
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
    assert len([p for p in (tmp_path / "runs").iterdir() if p.is_dir()]) == 2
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
    assert len([p for p in (tmp_path / "runs").iterdir() if p.is_dir()]) == 2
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


# A stand-in for a training script, for the grid's lock and signal paths: launch starts `<python> <script>.py <flags>`,
# and fake_grid gives paper_grid.py, as that Python, a shell script that runs this file. It records its arguments, its
# environment and whether it has a process group of its own, then waits; on SIGTERM or SIGUSR1 it writes a
# checkpoint.pt into a run folder and exits 75, as the scripts do (on SIGINT, which only a terminal sends it, it exits
# 1). It ends itself after 2 minutes.
FAKE_RUN = r'''
import json, os, signal, sys, time
from pathlib import Path

flags = sys.argv[2:]
run_id = "__".join(flags[flags.index(flag) + 1] for flag in ("--env-id", "--exp-name", "--seed"))
record = Path(os.environ["FAKE_RUN_RECORD"]) / run_id


def stop(signum, _frame):
    with open(f"{record}.signals", "a") as f:
        f.write(signal.Signals(signum).name + "\n")
    if signum == signal.SIGINT:
        sys.exit(1)
    folder = Path("runs") / f"{run_id}__{time.time_ns()}"
    folder.mkdir(parents=True)
    (folder / "checkpoint.pt").write_bytes(b"")
    sys.exit(75)


for s in (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT):
    signal.signal(s, stop)
Path(f"{record}.json").write_text(json.dumps({
    "pid": os.getpid(), "own_group": os.getpgrp() == os.getpid(), "argv": sys.argv[1:],
    "env": {k: os.environ.get(k) for k in ("CUDA_VISIBLE_DEVICES",)}}))
Path(f"{record}.ready").touch()
time.sleep(120)  # a test that failed before it stopped the run leaves no process behind
sys.exit(3)
'''
RUN0 = "pusht__dit1dlnet_pusht__0"
PUSHT_DIT = ["--filter", "table=1", "row=pusht", "method=dit1dlnet"]


def fake_setup(tmp_path: Path) -> dict:
    """FAKE_RUN as the runs' Python, a `scontrol` that records its arguments, and an environment outside SLURM."""
    bin_dir, record = tmp_path / "bin", tmp_path / "record"
    bin_dir.mkdir()
    record.mkdir()
    (tmp_path / "fake_run.py").write_text(FAKE_RUN)
    for name, body in (("python", f'exec {shlex.quote(sys.executable)} {shlex.quote(str(tmp_path / "fake_run.py"))} '
                                  '"$@"'),
                       ("scontrol", f'echo "$@" >> {shlex.quote(str(record / "scontrol.args"))}')):
        (bin_dir / name).write_text(f"#!/bin/sh\n{body}\n")
        (bin_dir / name).chmod(0o755)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    env.update(FAKE_RUN_RECORD=str(record), PATH=f"{bin_dir}{os.pathsep}{env.get('PATH', '')}")
    return {"python": bin_dir / "python", "record": record, "env": env, "workdir": tmp_path / "grid"}


def fake_grid(fake: dict, args: list, env: dict = None, **popen) -> subprocess.Popen:
    """paper_grid.py in --workdir fake["workdir"], its runs started with fake["python"] (launch's sys.executable)."""
    code = (f"import runpy, sys; sys.executable = {str(fake['python'])!r}; sys.argv[0] = {str(GRID)!r}; "
            "runpy.run_path(sys.argv[0], run_name='__main__')")
    return subprocess.Popen([sys.executable, "-c", code, "--workdir", str(fake["workdir"]), *map(str, args)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env or fake["env"], **popen)


def started(fake: dict, run_id: str, grid_proc: subprocess.Popen) -> dict:
    """Wait until the fake run `run_id` waits for a signal; its record."""
    ready, deadline = fake["record"] / f"{run_id}.ready", time.time() + 60
    while not ready.exists():
        assert grid_proc.poll() is None, grid_proc.communicate()
        assert time.time() < deadline, f"{run_id} did not start"
        time.sleep(0.05)
    ready.unlink()
    return json.loads((fake["record"] / f"{run_id}.json").read_text())


def finish(proc: subprocess.Popen) -> subprocess.CompletedProcess:
    out, err = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_exec_refuses_a_gpu_run_on_the_cpu_and_allow_cpu_runs_it(pusht_zarr, tmp_path):
    tiny = [*TINY, *NET_TINY["dit1dlnet_pusht"], "--dataset-path", pusht_zarr, "--eval-episodes", "1", "--num-envs",
            "1", "--max-episode-steps", "8"]  # no --no-cuda: the run wants a GPU
    assert not torch.cuda.is_available()  # the tests' machine
    exec_ = ["--exec", RUN0, "--workdir", tmp_path]
    error = assert_clean_error(grid([*exec_, "--", *tiny]), f"--exec {RUN0}", "torch sees no GPU", "--allow-cpu")
    assert "CUDA_VISIBLE_DEVICES" in error and "driver" in error
    local = ["--local", "--workdir", tmp_path, *PUSHT_DIT, "seed=0", "--", *tiny]
    assert_clean_error(grid(["--gpus", "0", *local]), "--gpus 0", "torch sees no GPU", "--gpus cpu")
    assert_clean_error(grid(["--allow-cpu", "--gpus", "cpu", *local]), "--allow-cpu is for --exec")
    assert not [p for p in (tmp_path / "runs").iterdir() if p.is_dir()]
    proc = grid([*exec_, "--allow-cpu", "--", *tiny], timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    [folder] = [p for p in (tmp_path / "runs").iterdir() if p.is_dir()]
    assert [e["step"] for e in json.loads((folder / "eval.json").read_text())["evaluations"]] == [2, 4]
    # the run's lock file beside it is no run folder: the run is complete
    assert (tmp_path / "runs" / f"{RUN0}.lock").is_file()
    proc = grid([*exec_, "--", *tiny])
    assert proc.returncode == 0 and f"skip {RUN0}: complete" in proc.stdout, proc.stdout + proc.stderr


def test_exec_holds_the_runs_lock_and_passes_sigusr1_and_sigterm_on_to_it(tmp_path):
    fake = fake_setup(tmp_path)
    slurm = {**fake["env"], "SLURM_JOB_ID": "1240", "SLURM_ARRAY_JOB_ID": "1234", "SLURM_ARRAY_TASK_ID": "7"}
    exec_ = ["--exec", RUN0, "--allow-cpu"]
    first = fake_grid(fake, exec_, env=slurm)
    run = started(fake, RUN0, first)
    assert not run["own_group"]  # under SLURM: in the task's group
    holder = (fake["workdir"] / "runs" / f"{RUN0}.lock").read_text()
    assert f"pid {first.pid}, SLURM job 1234_7" in holder
    # while it runs, a second --exec of it is refused, and a --local grid skips it
    second = finish(fake_grid(fake, exec_))
    assert second.returncode == 3
    assert_clean_error(second, f"--exec {RUN0}: already running", f"pid {first.pid}", "SLURM job 1234_7")
    local = finish(fake_grid(fake, ["--local", "--gpus", "cpu", "--skip-data-check", *PUSHT_DIT, "seed=0"]))
    assert local.returncode == 3 and f"skip {RUN0}: already running (host" in local.stdout, local.stdout + local.stderr
    assert "grid: 0 finished, 0 already complete, 0 failed, 1 running elsewhere" in local.stdout
    # SLURM's USR1 before the time limit: passed on, the run saves and exits 75, the task requeues itself
    os.kill(first.pid, signal.SIGUSR1)
    first = finish(first)
    assert first.returncode == 75 and "requeued SLURM job 1234_7" in first.stdout, first.stdout + first.stderr
    assert (fake["record"] / "scontrol.args").read_text() == "requeue 1234_7\n"
    assert (fake["record"] / f"{RUN0}.signals").read_text() == "SIGUSR1\n"
    # its next start resumes it; a SIGTERM (scancel, a preemption) is passed on, and the task is not requeued
    again = fake_grid(fake, exec_, env=slurm)
    run = started(fake, RUN0, again)
    [checkpoint] = (fake["workdir"] / "runs").glob(f"{RUN0}__*/checkpoint.pt")
    assert run["argv"][-2:] == ["--resume", str(checkpoint)]
    os.kill(again.pid, signal.SIGTERM)
    again = finish(again)
    assert again.returncode == 75 and "not requeued" in again.stdout, again.stdout + again.stderr
    assert (fake["record"] / "scontrol.args").read_text() == "requeue 1234_7\n"
    # outside SLURM: the run has a process group of its own (a Ctrl-C reaches only --exec), and exit 75 says so
    alone = fake_grid(fake, exec_)
    assert started(fake, RUN0, alone)["own_group"]
    os.kill(alone.pid, signal.SIGTERM)
    alone = finish(alone)
    assert alone.returncode == 75 and f"preempted: {RUN0} stopped (exit 75 after SIGTERM)" in alone.stdout
    assert "on the next --exec" in alone.stdout
    assert (fake["record"] / f"{RUN0}.signals").read_text() == "SIGUSR1\nSIGTERM\nSIGTERM\n"
    # the run inherits the lock: it holds it after its --exec was killed, until it exits
    killed = fake_grid(fake, exec_)
    orphan = started(fake, RUN0, killed)["pid"]
    try:
        killed.kill()
        killed.wait(timeout=60)  # not communicate: the run holds its pipes
        assert finish(fake_grid(fake, exec_)).returncode == 3
    finally:
        os.kill(orphan, signal.SIGTERM)
    with open(fake["workdir"] / "runs" / f"{RUN0}.lock") as lock:
        deadline = time.time() + 60
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                assert time.time() < deadline, "the run's lock was not released when it exited"
                time.sleep(0.05)
    killed.communicate(timeout=60)
    paper_grid = load_script("paper_grid", GRID)
    assert paper_grid.slurm_job_id({"SLURM_JOB_ID": "99"}) == "99" and paper_grid.slurm_job_id({}) is None


def test_ctrl_c_asks_a_local_grids_runs_to_save_and_waits_for_them(tmp_path):
    fake = fake_setup(tmp_path)
    # its own process group, as a terminal's foreground job: a Ctrl-C is SIGINT to the whole group
    proc = fake_grid(fake, ["--local", "--gpus", "cpu,cpu", "--skip-data-check", *PUSHT_DIT, "seed=0,1,2"],
                     process_group=0)
    runs = {seed: started(fake, f"pusht__dit1dlnet_pusht__{seed}", proc) for seed in (0, 1)}
    assert all(run["own_group"] and run["env"]["CUDA_VISIBLE_DEVICES"] == "" for run in runs.values())
    os.kill(runs[0]["pid"], signal.SIGTERM)  # a run stopped from outside: preempted, not failed; seed 2 starts
    run2 = started(fake, "pusht__dit1dlnet_pusht__2", proc)
    os.killpg(proc.pid, signal.SIGINT)
    proc = finish(proc)
    assert proc.returncode == 130, proc.stdout + proc.stderr
    assert "stopping (SIGINT): asked 2 running runs to save their checkpoint" in proc.stderr
    for seed in (0, 1, 2):
        assert re.search(rf"^preempted pusht__dit1dlnet_pusht__{seed} \(exit 75, ", proc.stdout, flags=re.M)
        assert (fake["record"] / f"pusht__dit1dlnet_pusht__{seed}.signals").read_text() == "SIGTERM\n"
    assert "FAILED" not in proc.stdout and "grid: 0 finished, 0 already complete, 0 failed, 3 preempted" in proc.stdout
    assert run2["pid"] not in (runs[0]["pid"], runs[1]["pid"])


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


def test_sigterm_then_exec_again_resumes_bit_identical_to_the_uninterrupted_run(pusht_zarr, tmp_path):
    """The issue's acceptance: SIGTERM to `--exec` mid-run (it passes the signal on; the run finishes its step,
    writes checkpoint.pt at that step, which is no evaluation step, and exits 75: preempted), then `--exec` again
    (what a requeued task does) resumes it; it ends with the weights, optimizer, generator, losses and scores of the
    same --exec run left alone."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tiny = [*TINY, *NET_TINY["dit1dlnet_pusht"], "--dataset-path", pusht_zarr, "--no-cuda", "--total-steps", "200",
            "--eval-every", "200", "--eval-episodes", "1", "--num-envs", "1", "--max-episode-steps", "8"]

    def exec_in(workdir: Path) -> list:
        return [sys.executable, str(GRID), "--exec", RUN0, "--workdir", str(workdir), "--", *tiny]

    def finished(workdir: Path) -> tuple:
        [folder] = [p for p in (workdir / "runs").iterdir() if p.is_dir()]
        acc = EventAccumulator(str(folder))
        acc.Reload()
        losses = {e.step: e.value for e in acc.Scalars("losses/loss")}  # the resumed run's values come last
        evaluations = json.loads((folder / "eval.json").read_text())["evaluations"]
        assert [e["step"] for e in evaluations] == [200]  # the resumed run evaluates at evaluation steps only
        return torch.load(folder / "checkpoint.pt", weights_only=False), losses, evaluations[-1]["scores"]

    whole = subprocess.run(exec_in(tmp_path / "whole"), capture_output=True, text=True, timeout=300)
    assert whole.returncode == 0, whole.stdout + whole.stderr
    expected, expected_losses, expected_scores = finished(tmp_path / "whole")

    stopped = subprocess.Popen(exec_in(tmp_path / "stopped"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    for line in stopped.stdout:
        if line.startswith("DiT1dLnet:"):  # the run's parameter line: its handler is set, training starts
            break
    time.sleep(0.5)
    stopped.send_signal(signal.SIGTERM)
    out = stopped.communicate(timeout=120)[0]
    assert stopped.returncode == 75, out
    [folder] = [p for p in (tmp_path / "stopped" / "runs").iterdir() if p.is_dir()]
    step = torch.load(folder / "checkpoint.pt", weights_only=False)["step"]
    assert 0 < step < 200 and f"stopped by SIGTERM at step {step}" in out and "preempted" in out, out
    assert not (folder / "eval.json").exists()  # not an evaluation step: nothing was evaluated

    again = subprocess.run(exec_in(tmp_path / "stopped"), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and f"at step {step}" in again.stdout, again.stdout + again.stderr
    final, losses, scores = finished(tmp_path / "stopped")
    assert final["step"] == expected["step"] == 200
    assert_same_weights(expected, final)
    assert torch.equal(final["rng"]["generator"], expected["rng"]["generator"])
    assert [s["step"] for s in final["optimizer"]["state"].values()] == \
        [s["step"] for s in expected["optimizer"]["state"].values()]
    assert all(torch.equal(a["exp_avg"], b["exp_avg"]) for a, b in zip(final["optimizer"]["state"].values(),
                                                                        expected["optimizer"]["state"].values()))
    assert losses == expected_losses and len(losses) == 200
    assert scores == pytest.approx(expected_scores, rel=0, abs=1e-12)  # gym-pusht's set-order rounding
