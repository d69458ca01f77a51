"""The paper's experiment grid as data, and the commands that run it: Tables 1-3 as runs of our nine scripts.

Table 1 is 10 tasks x {DiT1dLnet, DiffusionPolicy (UNet), DiffusionBC} x seeds 0-2; Table 2 is the Kitchen row of
those runs, read as p1..p4; Table 3 is 5 DiT1dLnet ablations on 7 of the tasks x 3 seeds, whose "Full model" row is
Table 1's DiT1dLnet. That is 90 + 105 = 195 runs. Each run is one command of a script: the paper's recipe (Table A1,
the scripts' defaults; `--recipe paper`) or the CPU recipe of benchmarks/*_cpu_recipe*.sh (`--recipe cpu`, the flags
of the recipe's `exec python ...` line), plus the run's --env-id, --exp-name, --seed, --save-model and ablation flag.
Flags after `--` are appended to every command and replace a recipe flag of the same name.

    python benchmarks/paper_grid.py --check-data > prepare.sh && bash prepare.sh      # 1. the data each row needs
    python benchmarks/paper_grid.py --slurm grid.sbatch && sbatch grid.sbatch         # 2. a job array, 1 GPU a task
    python benchmarks/paper_grid.py --local --gpus 0,1,2,3                            #    or one machine's GPUs
    python benchmarks/results_table.py runs                                           # 3. Tables 1-3 vs the paper
    python benchmarks/paper_grid.py --dry-run --filter table=3 row=square-ph          # the commands, one a line
    python benchmarks/paper_grid.py --local --gpus 0 --filter row=lift-ph -- --amp bf16

Every run starts in --workdir (default: the repository root), so its folder is <workdir>/runs/<env_id>__<exp_name>__
<seed>__<time>/. The grid is resumable: a run whose eval.json reaches its --total-steps is skipped, and a run with a
checkpoint.pt but no final evaluation is continued with `--resume` (the same flags). A SLURM task decides this when
it starts (`--exec RUN_ID`), so resubmitting the same file after a failure or a scancel finishes the grid.

Stopping and preemption: on SIGTERM or SIGUSR1 a script saves its checkpoint at the end of its current step and exits
75 ("preempted; resume me"). --exec passes these signals on to its run, and Ctrl-C as SIGTERM; --local sends its runs
SIGTERM on any of the three; a second Ctrl-C kills them. SLURM sends a task USR1 --slurm-signal-s seconds before its
time limit: the task then requeues itself (`scontrol requeue`), and its next start resumes the run. After SIGTERM
(scancel, a preemption) it does not: SLURM requeues a preempted task itself where the partition says so; else submit
the file again. A run's lock, <workdir>/runs/<run_id>.lock, refuses a second --exec or --local of it (exit 3) while
it runs. A run that wants a GPU is refused on the CPU: `--gpus cpu` (--local), --allow-cpu (--exec) or `-- --no-cuda`
run it there on purpose.
"""
import fcntl
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

REPO = Path(__file__).resolve().parents[1]

# ---------------------------------------------------------------------------------------------------- the grid
# Table 1's rows, in the paper's order: (benchmark family, --env-id). The Kitchen row's --env-id is --kitchen-env-id.
ROWS = {"pusht": ("pusht", "pusht"), "relay-kitchen": ("kitchen", None),
        "lift-ph": ("robomimic", "lift-ph"), "lift-mh": ("robomimic", "lift-mh"),
        "can-ph": ("robomimic", "can-ph"), "can-mh": ("robomimic", "can-mh"),
        "square-ph": ("robomimic", "square-ph"), "square-mh": ("robomimic", "square-mh"),
        "transport-ph": ("robomimic", "transport-ph"), "toolhang-ph": ("robomimic", "tool_hang-ph")}
# relay-kitchen is 566 human demonstrations; the nearest official set is Minari's D4RL/kitchen/mixed-v2 (human demos
# of tasks in many orders). The CPU recipe learns from the generated kitchen-complete (kitchen_cpu_recipe.sh).
KITCHEN_ENV_ID = {"paper": "kitchen-mixed", "cpu": "kitchen-complete"}
METHODS = {"dit1dlnet": "DiT1dLnet", "unet": "DiffusionPolicy", "dbc": "DiffusionBC"}
SCRIPTS = {("pusht", "dit1dlnet"): "dit1dlnet_pusht", ("pusht", "unet"): "diffusion_policy_unet",
           ("pusht", "dbc"): "diffusion_bc",
           ("robomimic", "dit1dlnet"): "dit1dlnet_robomimic", ("robomimic", "unet"): "diffusion_policy_unet_robomimic",
           ("robomimic", "dbc"): "diffusion_bc_robomimic",
           ("kitchen", "dit1dlnet"): "dit1dlnet_kitchen", ("kitchen", "unet"): "diffusion_policy_unet_kitchen",
           ("kitchen", "dbc"): "diffusion_bc_kitchen"}
CPU_RECIPES = {(family, method): f"benchmarks/{family}_cpu_recipe{suffix}.sh" for family in ("pusht", "robomimic",
               "kitchen") for method, suffix in (("dit1dlnet", ""), ("unet", "_unet"), ("dbc", "_dbc"))}
# Table 3: each ablation is one flag of the dit1dlnet_* scripts, and an exp_name suffix (as in docs/runs/).
VARIANTS = {"only_dit": ["--no-cnn-decoder"], "only_cnn": ["--no-dit-blocks"], "film_shift": ["--film-shift"],
            "single_residual": ["--residual", "single"], "no_residual": ["--residual", "none"]}
VARIANT_LABELS = {"full": "Full model", "only_dit": "Only DiT", "only_cnn": "Only CNN1d",
                  "film_shift": "with FiLM shift", "single_residual": "Single residual", "no_residual": "No residual"}
TABLE3_ROWS = ("pusht", "relay-kitchen", "lift-ph", "can-ph", "square-ph", "transport-ph", "toolhang-ph")
SEEDS = (0, 1, 2)  # "Each method is trained with 3 different random seeds" (Section 5)
TOTAL_STEPS = 1_000_000  # every script's default --total-steps (Table A1: 10^6 gradient steps)
# What a full evaluation costs, per row: the scripts' default episode limit (Diffusion Policy's) and envs stepped
# together; 50 episodes each, 10 evaluations a run (--eval-every 100000). benchmarks/gpu_check.py scales by these.
EPISODE_STEPS = {"pusht": 300, "relay-kitchen": 280, "lift-ph": 400, "lift-mh": 500, "can-ph": 400, "can-mh": 500,
                 "square-ph": 400, "square-mh": 500, "transport-ph": 700, "toolhang-ph": 700}
EVAL_ENVS = {"pusht": 50, "robomimic": 10, "kitchen": 10}
EVAL_EPISODES, EVALUATIONS = 50, 10

# ------------------------------------------------------------------------------------------- the paper's numbers
# Table 1 (low dim, state based): LAST / MAX score (Push-T coverage, robomimic success rate, Kitchen
# (p1 + p2 + p3 + p4) / 4, Appendix A.2), each a mean over 3 seeds and 50 episodes.
PAPER_TABLE1 = {
    "pusht": {"unet": (0.994, 1.000), "dbc": (0.990, 0.990), "dit1dlnet": (1.000, 1.000)},
    "relay-kitchen": {"unet": (0.990, 1.000), "dbc": (0.811, 0.892), "dit1dlnet": (1.000, 1.000)},
    "lift-ph": {"unet": (1.000, 1.000), "dbc": (0.990, 1.000), "dit1dlnet": (1.000, 1.000)},
    "lift-mh": {"unet": (1.000, 1.000), "dbc": (0.921, 1.000), "dit1dlnet": (1.000, 1.000)},
    "can-ph": {"unet": (0.990, 1.000), "dbc": (0.910, 1.000), "dit1dlnet": (0.982, 1.000)},
    "can-mh": {"unet": (0.992, 1.000), "dbc": (0.772, 0.885), "dit1dlnet": (0.990, 1.000)},
    "square-ph": {"unet": (0.700, 0.905), "dbc": (0.663, 0.761), "dit1dlnet": (0.945, 0.983)},
    "square-mh": {"unet": (0.623, 0.811), "dbc": (0.427, 0.520), "dit1dlnet": (0.835, 0.903)},
    "transport-ph": {"unet": (0.842, 0.880), "dbc": (0.172, 0.341), "dit1dlnet": (0.443, 0.611)},
    "toolhang-ph": {"unet": (0.724, 0.864), "dbc": (0.153, 0.365), "dit1dlnet": (0.806, 0.902)}}
# Table 2: p1..p4 on Kitchen.
PAPER_TABLE2 = {"unet": (1.000, 1.000, 1.000, 0.990), "dbc": (1.000, 0.983, 0.761, 0.552),
                "dit1dlnet": (1.000, 1.000, 1.000, 1.000)}
# Table 3: MAX of each variant (its Full model row is not Table 1's MAX on transport-ph, 0.783 against 0.611).
PAPER_TABLE3 = {variant: dict(zip(TABLE3_ROWS, values)) for variant, values in {
    "full": (1.000, 1.000, 1.000, 1.000, 0.983, 0.783, 0.902),
    "only_dit": (1.000, 1.000, 1.000, 1.000, 0.968, 0.643, 0.583),
    "only_cnn": (0.990, 0.994, 1.000, 1.000, 0.764, 0.342, 0.361),
    "film_shift": (1.000, 0.998, 1.000, 1.000, 0.958, 0.744, 0.873),
    "single_residual": (1.000, 0.963, 1.000, 1.000, 0.832, 0.391, 0.422),
    "no_residual": (1.000, 0.712, 1.000, 1.000, 0.827, 0.327, 0.371)}.items()}


@dataclass
class Args:
    dry_run: bool = False
    """print the command of every selected run still to do (one a line; --resume where it continues)"""
    check_data: bool = False
    """print the commands that provide the data the selected runs lack (a shell script: `> prepare.sh`)"""
    slurm: Optional[str] = None
    """write a SLURM job array here, one GPU and one run per task"""
    local: bool = False
    """run the selected runs on this machine, one run per --gpus slot at a time"""
    gpus: str = "0"
    """with --local: the CUDA_VISIBLE_DEVICES of each slot, comma-separated (`cpu` for a slot with no GPU)"""
    exec: Optional[str] = None
    """run the one run named <env_id>__<exp_name>__<seed> (what a SLURM task calls): skip, resume or start it"""
    filter: List[str] = field(default_factory=list)
    """select runs: KEY=V1,V2 terms, all of which must match; keys table (1, 2, 3), row, method (dit1dlnet, unet,
    dbc), variant (full, only_dit, only_cnn, film_shift, single_residual, no_residual), seed"""
    recipe: str = "paper"
    """paper: the scripts' defaults (Table A1); cpu: the flags of benchmarks/*_cpu_recipe*.sh"""
    workdir: str = str(REPO)
    """where every run starts: its folder is <workdir>/runs/<run_name>"""
    kitchen_env_id: Optional[str] = None
    """--env-id of the relay-kitchen row (default: kitchen-mixed for --recipe paper, kitchen-complete for cpu)"""
    offline: bool = False
    """--check-data: do not probe the official download servers; offer our generators"""
    skip_data_check: bool = False
    """launch without checking the data first"""
    slurm_time: str = "24:00:00"
    """#SBATCH --time of each task (an interrupted run resumes when the array is submitted again)"""
    slurm_cpus: int = 10
    """#SBATCH --cpus-per-task (robomimic and Kitchen evaluate in 10 env processes)"""
    slurm_mem: str = "16G"
    """#SBATCH --mem of each task (robomimic and Kitchen evaluate in 10 env workers, ten robosuite ones take ~8 GB)"""
    slurm_signal_s: int = 180
    """seconds before a task's time limit that SLURM sends USR1: the run ends its step (or evaluation) and saves"""
    allow_cpu: bool = False
    """--exec and the --slurm file's tasks: run a run that wants a GPU on the CPU when torch sees none (else refused)"""
    sbatch: List[str] = field(default_factory=list)
    """extra #SBATCH options, e.g. --sbatch=--partition=gpu --sbatch=--account=lab"""


class UserError(Exception):
    pass


@dataclass
class Run:
    row: str
    method: str
    variant: str  # "full", or a Table 3 ablation
    seed: int
    tables: tuple
    family: str
    script: str
    env_id: str
    exp_name: str
    flags: list  # the script's flags, recipe and extra ones merged

    @property
    def run_id(self) -> str:
        """The prefix of its run folder's name."""
        return f"{self.env_id}__{self.exp_name}__{self.seed}"

    @property
    def total_steps(self) -> int:
        return int(flag_value(self.flags, "--total-steps") or TOTAL_STEPS)


def flag_groups(tokens: list) -> list:
    """['--a', '1', '2', '--b'] -> [['--a', '1', '2'], ['--b']]: each flag with the values that follow it."""
    groups = []
    for token in tokens:
        if token.startswith("--") or not groups:
            groups.append([token])
        else:
            groups[-1].append(token)
    return groups


def flag_key(flag: str) -> str:
    """--no-save-model and --save-model are one flag."""
    name = flag[2:]
    return name[3:] if name.startswith("no-") else name


def merge_flags(*parts: list) -> list:
    """Later flags replace earlier ones of the same name (the last one is the one kept, at the end)."""
    merged = {}
    for tokens in parts:
        for group in flag_groups(tokens):
            merged.pop(flag_key(group[0]), None)
            merged[flag_key(group[0])] = group
    return [token for group in merged.values() for token in group]


def flag_value(flags: list, flag: str) -> Optional[str]:
    for group in flag_groups(flags):
        if group[0] == flag and len(group) > 1:
            return group[1]
    return None


def recipe_flags(path: Path) -> list:
    """The flags of a CPU recipe's `exec python <script>.py ...` line (without "$@")."""
    text = path.read_text().replace("\\\n", " ")
    for line in text.splitlines():
        tokens = shlex.split(line, comments=True)
        if tokens[:2] == ["exec", "python"]:
            return [t for t in tokens[3:] if t != "$@"]
    raise UserError(f"{path} has no `exec python <script>.py ...` line")


def build_grid(recipe: str = "paper", kitchen_env_id: Optional[str] = None, extra: Optional[list] = None) -> list:
    """Every run of Tables 1-3, in table order."""
    if recipe not in ("paper", "cpu"):
        raise UserError(f"--recipe {recipe} is not a recipe; choose paper or cpu")
    kitchen_env_id = kitchen_env_id or KITCHEN_ENV_ID[recipe]
    runs = []
    cells = [(row, method, "full") for row in ROWS for method in METHODS]
    cells += [(row, "dit1dlnet", variant) for variant in VARIANTS for row in TABLE3_ROWS]
    for row, method, variant in cells:
        family, env_id = ROWS[row]
        env_id = env_id or kitchen_env_id
        script = SCRIPTS[family, method]
        base = recipe_flags(REPO / CPU_RECIPES[family, method]) if recipe == "cpu" else []
        exp_name = (flag_value(base, "--exp-name") or script) + ("" if variant == "full" else f"_{variant}")
        tables = (1,) if variant == "full" else (3,)
        tables += (2,) if family == "kitchen" and variant == "full" else ()
        tables += (3,) if variant == "full" and method == "dit1dlnet" and row in TABLE3_ROWS else ()
        for seed in SEEDS:
            flags = merge_flags(base, ["--env-id", env_id, "--exp-name", exp_name, "--seed", str(seed),
                                       "--save-model"], VARIANTS.get(variant, []), extra or [])
            runs.append(Run(row, method, variant, seed, tuple(sorted(tables)), family, script, env_id, exp_name,
                            flags))
    return runs


def select(runs: list, terms: list) -> list:
    """Keep the runs that match every KEY=V1,V2 term."""
    choices = {"table": ["1", "2", "3"], "row": list(ROWS), "method": list(METHODS),
               "variant": list(VARIANT_LABELS), "seed": [str(s) for s in SEEDS]}
    for term in terms:
        key, _, values = term.partition("=")
        if key not in choices or not values:
            raise UserError(f"--filter {term} is not KEY=V1,V2 with KEY one of {', '.join(choices)}")
        wanted = values.split(",")
        unknown = [v for v in wanted if v not in choices[key]]
        if unknown:
            raise UserError(f"--filter {key}={','.join(unknown)}: choose from {', '.join(choices[key])}")
        if key == "table":
            runs = [r for r in runs if any(str(t) in wanted for t in r.tables)]
        else:
            runs = [r for r in runs if str(getattr(r, key)) in wanted]
    return runs


def classify(env_id: str, exp_name: str) -> Optional[tuple]:
    """(row, method, variant, recipe) of a run folder named as the grid names its runs (exp_name: the script's stem or
    its CPU recipe's exp_name, then _<variant> for an ablation), else None. benchmarks/results_table.py places the
    groups in Tables 1-3 with it."""
    row = next((r for r, (_, e) in ROWS.items() if e == env_id), "relay-kitchen" if env_id.startswith("kitchen-")
               else None)
    variant = next((v for v in VARIANTS if exp_name.endswith(f"_{v}")), "full")
    stem = exp_name if variant == "full" else exp_name[:-len(variant) - 1]
    recipe = "cpu" if stem.endswith("_cpu") else "paper"
    stem = stem[:-len("_cpu")] if recipe == "cpu" else stem
    match = [key for key, script in SCRIPTS.items() if script == stem]
    if row is None or not match or match[0][0] != ROWS[row][0] or (variant != "full" and match[0][1] != "dit1dlnet"):
        return None
    return row, match[0][1], variant, recipe


# ------------------------------------------------------------------------------------------------ resumability
def evaluated_step(run_dir: Path) -> int:
    """The last evaluated step in a run folder's eval.json (0 when it has none, or it cannot be read)."""
    import json

    try:
        with open(run_dir / "eval.json") as f:
            return max((e["step"] for e in json.load(f)["evaluations"]), default=0)
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def run_status(run: Run, workdir: Path) -> tuple:
    """("done", folder) when an eval.json reaches the run's --total-steps; ("resume", checkpoint) when a folder holds
    a checkpoint.pt (the newest such folder); else ("new", None)."""
    folders = sorted((p for p in (workdir / "runs").glob(f"{run.run_id}__*")
                      if p.is_dir() and len(p.name.split("__")) == 4), key=lambda p: p.name.split("__")[3])
    for folder in folders:
        if evaluated_step(folder) >= run.total_steps:
            return "done", folder
    for folder in reversed(folders):
        if (folder / "checkpoint.pt").is_file():
            return "resume", folder / "checkpoint.pt"
    return "new", None


def command(run: Run, workdir: Path, resume: Optional[Path] = None, python: str = "python") -> list:
    script = REPO / f"{run.script}.py"
    shown = os.path.relpath(script, workdir) if script.is_relative_to(workdir) else str(script)
    return [python, shown, *run.flags, *(["--resume", str(resume)] if resume is not None else [])]


# ---------------------------------------------------------------------------------------------------- the data
def data_roots(workdir: Path) -> list:
    """Where the scripts look for data: data/ and ../shared/data/ beside the folder they start in and beside the
    scripts (their data_roots())."""
    roots = []
    for base in (workdir, REPO):
        for root in (base / "data", base.parent / "shared" / "data"):
            if root not in roots:
                roots.append(root)
    return roots


def minari_root() -> Path:
    return Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets")


def dataset_need(run: Run, workdir: Path) -> tuple:
    """(name, candidate files, whether one exists, the official source, our generator's command) of a run's data,
    looked for where the run's script looks (its locate_dataset)."""
    given = flag_value(run.flags, "--dataset-path")
    if run.family == "pusht":
        name, relpaths = "pusht", ["pusht/pusht_cchi_v7_replay.zarr"]
        url = "https://diffusion-policy.cs.columbia.edu/data/training/pusht.zip"
        official = (f"mkdir -p {REPO}/data && curl -fL -o {REPO}/data/pusht.zip {url} && "
                    f"unzip -q -o {REPO}/data/pusht.zip -d {REPO}/data && rm {REPO}/data/pusht.zip")
        generator = None  # no generator for Push-T: the official replay buffer is the data
    elif run.family == "robomimic":
        task, quality = run.env_id.rsplit("-", 1)
        name, relpaths = run.env_id, [f"robomimic/{task}/{quality}/low_dim_v15.hdf5"]
        url = ("https://huggingface.co/datasets/robomimic/robomimic_datasets/resolve/main/v1.5/"
               f"{task}/{quality}/low_dim_v15.hdf5")
        target = given or f"{REPO}/data/{relpaths[0]}"
        official = f"mkdir -p {Path(target).parent} && curl -fL -o {target} {url}"
        generator = (f"python scripts/generate_robomimic_demos.py --task {task} --quality {quality} --num-demos 200"
                     + (f" --out {given}" if given else ""))
    else:
        kind = run.env_id.split("-", 1)[1]
        name, relpaths = run.env_id, [f"minari/dit1dlnet/kitchen-{kind}-v0/data/main_data.hdf5"]
        url = "https://huggingface.co/datasets/farama-minari/D4RL"
        official = f"minari download D4RL/kitchen/{kind}-v2"
        generator = (f"python scripts/generate_kitchen_demos.py --dataset {kind} --num-demos 100"
                     + (f" --out {given}" if given else "")) if kind in ("complete", "mixed") else None
    if given:
        candidates = [Path(given)] + ([Path(given) / "data" / "main_data.hdf5", Path(given) / "main_data.hdf5"]
                                      if run.family == "kitchen" else [])
        name = f"{name} ({given})"
    else:
        candidates = [root / rel for root in data_roots(workdir) for rel in relpaths]
        if run.family == "kitchen":
            kind = run.env_id.split("-", 1)[1]
            candidates += [minari_root() / f"D4RL/kitchen/{kind}-v2/data/main_data.hdf5",
                           minari_root() / relpaths[0].split("/", 1)[1]]
    found = any(c.exists() for c in candidates)
    if given and run.family == "kitchen" and not found:
        official = None  # minari downloads into its own folder, not to a --dataset-path
    return name, candidates, found, (url, official), generator


def reachable(url: str) -> bool:
    try:
        urllib.request.urlopen(urllib.request.Request(url, method="HEAD"), timeout=5)
        return True
    except Exception:
        return False


def check_data(runs: list, workdir: Path, offline: bool, out=sys.stdout) -> list:
    """Report on stderr which datasets the runs need and have; print the commands that provide the missing ones on
    `out` (the official download where its server answers, else our generator). Returns the missing names."""
    needs = {}
    for run in runs:
        need = dataset_need(run, workdir)
        needs.setdefault(need[0], need)
    missing, lines = [], []
    for name, candidates, found, (url, official), generator in needs.values():
        if found:
            print(f"data: {name}: found {next(c for c in candidates if c.exists())}", file=sys.stderr)
            continue
        missing.append(name)
        online = not offline and official is not None and reachable(url)
        how = official if online or generator is None else generator
        print(f"data: {name}: MISSING (looked in {', '.join(str(c) for c in candidates[:4])}"
              f"{', ...' if len(candidates) > 4 else ''}); {'official download' if how == official else 'generator'}:"
              f" {how}", file=sys.stderr)
        if how is None:
            lines.append(f"# {name}: no generator writes this set and no download fits; pass --dataset-path")
        else:
            lines.append(how if online or generator is None else f"{how}  # offline: our scripted demos, "
                         "not the official human ones")
    if lines:
        print(f"cd {shlex.quote(str(REPO))}", file=out)
        print("\n".join(lines), file=out)
    return missing


# --------------------------------------------------------------------------------------------------- launching
PREEMPTED = 75  # a script's exit status after SIGTERM or SIGUSR1, its checkpoint saved: "resume me" (EX_TEMPFAIL)
STOP_SIGNALS = (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT)


class AlreadyRunning(Exception):
    pass


def slurm_job_id(environ=os.environ) -> Optional[str]:
    """The id `scontrol requeue` takes: <array job>_<task> for an array task, else the job's; None outside SLURM."""
    if environ.get("SLURM_ARRAY_JOB_ID") and environ.get("SLURM_ARRAY_TASK_ID"):
        return f"{environ['SLURM_ARRAY_JOB_ID']}_{environ['SLURM_ARRAY_TASK_ID']}"
    return environ.get("SLURM_JOB_ID")


def lock_run(run: Run, workdir: Path) -> int:
    """Lock <workdir>/runs/<run_id>.lock (a file, which run_status's run folders <run_id>__<time>/ never match), write
    its holder into it and return its descriptor; raise AlreadyRunning, naming the holder, when another process has it.

    flock(LOCK_EX | LOCK_NB) excludes the other processes of this host, and those of other hosts on NFSv4 (Linux sends
    flock to the server as a whole-file lock), but not on a share mounted with local_lock=flock or all (Lustre: only
    with its `flock` mount option). The lock belongs to the open file, which the run inherits (launch's pass_fds): it
    holds until the run and this process have both exited, however they end (the NFSv4 server drops a dead node's
    locks when its lease runs out). The file stays: deleting it would let two processes lock two files of one name."""
    path = workdir / "runs" / f"{run.run_id}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.read(fd, 1000).decode(errors="replace").strip() or "a process that has not written its name yet"
        os.close(fd)
        raise AlreadyRunning(f"already running ({holder}; lock {path})")
    except OSError as exc:  # a file system without locks: run, and say that nothing refuses a second start
        print(f"warning: cannot lock {path} ({exc.strerror}): a second --exec or --local of {run.run_id} would not be "
              "refused", file=sys.stderr)
        return fd
    os.ftruncate(fd, 0)
    os.write(fd, f"host {socket.gethostname()}, pid {os.getpid()}, SLURM job {slurm_job_id() or '-'}, since "
                 f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode())
    return fd


def launch(run: Run, workdir: Path, lock: int, resume: Optional[Path] = None, log=None,
           env=None) -> subprocess.Popen:
    """Start one run (with --resume `resume`) with its output to `log`, holding `lock` for its lifetime. Outside SLURM
    the run has a process group of its own, so that a Ctrl-C in the terminal reaches only this process, which asks the
    run to stop with SIGTERM; under SLURM it stays in the task's group, which every SLURM process tracker signals and
    kills at the task's end."""
    cmd = command(run, workdir, resume, python=sys.executable)
    line = f"[{time.strftime('%Y-%m-%d %H:%M:%S')}] {'resume' if resume else 'start'}: {shlex.join(cmd)}\n"
    (log or sys.stdout).write(line)
    (log or sys.stdout).flush()
    return subprocess.Popen(cmd, cwd=workdir, stdout=log, stderr=subprocess.STDOUT if log else None,
                            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}, pass_fds=(lock,),
                            process_group=None if "SLURM_JOB_ID" in os.environ else 0)


def check_gpu_slots(runs: list, slots: list):
    """--local: refuse a GPU slot in which torch would see no GPU. Each slot is probed in a subprocess with its
    CUDA_VISIBLE_DEVICES, as its runs get it: the variable indexes the GPUs a process sees without it, not those of
    this process's own CUDA_VISIBLE_DEVICES, and torch reads it once, when CUDA starts."""
    gpu_slots = list(dict.fromkeys(s for s in slots if s != "cpu"))
    if not gpu_slots or all("--no-cuda" in run.flags for run in runs):
        return
    probe = "import torch; print(int(torch.cuda.is_available()))"
    probes = {slot: subprocess.Popen([sys.executable, "-c", probe], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     text=True, env={**os.environ, "CUDA_VISIBLE_DEVICES": slot}) for slot in gpu_slots}
    blind = [slot for slot, proc in probes.items() if proc.communicate()[0].strip() != "1"]
    if blind:
        raise UserError(f"--gpus {','.join(blind)}: torch sees no GPU with CUDA_VISIBLE_DEVICES={blind[0]}; check the "
                        "driver (nvidia-smi) and that the slot is a GPU index of this machine, or run on the CPU on "
                        "purpose with a `cpu` slot (--gpus cpu) or -- --no-cuda")


def run_local(runs: list, workdir: Path, slots: list) -> int:
    """One run per slot at a time, the queue in table order. SIGINT (Ctrl-C), SIGTERM and SIGUSR1 stop the grid: no
    run starts any more, and each running one is sent SIGTERM, saves its checkpoint at the end of its step and exits
    75; this waits for them, and a second Ctrl-C kills them. Returns the exit status: 128 + the signal when stopped,
    1 when a run failed, 75 when one was preempted, 3 when one was running elsewhere, else 0."""
    (workdir / "logs").mkdir(parents=True, exist_ok=True)
    queue, active, failed, preempted, elsewhere, done, skipped = list(runs), {}, [], [], [], 0, 0
    total, received, stopping, killed = len(runs), [], False, False
    previous = {s: signal.signal(s, lambda signum, _frame: received.append(signum)) for s in STOP_SIGNALS}
    try:
        while queue or active:
            if received and not stopping:
                stopping, queue = True, []
                for run, proc, *_ in active.values():
                    proc.send_signal(signal.SIGTERM)
                print(f"stopping ({signal.Signals(received[0]).name}): asked {len(active)} running runs to save their "
                      "checkpoint and exit; waiting for them (Ctrl-C again kills them, losing their steps since their "
                      "last checkpoint)", file=sys.stderr, flush=True)
            if received.count(signal.SIGINT) > 1 and not killed:
                killed = True
                for run, proc, *_ in active.values():
                    proc.kill()
            for index, slot in [(i, s) for i, s in enumerate(slots) if i not in active]:  # a slot may repeat
                while queue:
                    run = queue.pop(0)
                    try:
                        lock = lock_run(run, workdir)
                    except AlreadyRunning as exc:
                        elsewhere.append(run.run_id)
                        print(f"skip {run.run_id}: {exc}", flush=True)
                        continue
                    status, path = run_status(run, workdir)
                    if status == "done":
                        os.close(lock)
                        skipped += 1
                        print(f"skip {run.run_id}: complete", flush=True)
                        continue
                    log = open(workdir / "logs" / f"{run.run_id}.log", "a")
                    visible = "" if slot == "cpu" else slot
                    proc = launch(run, workdir, lock, path if status == "resume" else None, log,
                                  env={"CUDA_VISIBLE_DEVICES": visible})
                    active[index] = (run, proc, log, lock, time.time())
                    print(f"[{total - len(queue)}/{total}] {run.run_id} on {'GPU ' + slot if visible else 'CPU'} "
                          f"-> {log.name}", flush=True)
                    break
            for index, (run, proc, log, lock, start) in list(active.items()):
                if proc.poll() is not None:
                    log.close()
                    os.close(lock)
                    del active[index]
                    code = proc.returncode
                    if code == 0 and run_status(run, workdir)[0] == "done":
                        done, outcome = done + 1, "done"
                    elif code == PREEMPTED or (stopping and code < 0):  # saved, or killed: its last checkpoint stays
                        preempted.append(run.run_id)
                        outcome = "preempted"
                    else:
                        failed.append(run.run_id)
                        outcome = "FAILED"
                    print(f"{outcome} {run.run_id} (exit {code}, {time.time() - start:.0f} s)", flush=True)
            time.sleep(0.5)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(f"grid: {done} finished, {skipped} already complete, {len(failed)} failed"
          + (f" ({', '.join(failed)}; see {workdir / 'logs'})" if failed else "")
          + (f", {len(preempted)} preempted (they resume from their checkpoint when the grid starts again)"
             if preempted else "") + (f", {len(elsewhere)} running elsewhere" if elsewhere else ""), flush=True)
    if stopping:
        return 128 + received[0]
    return 1 if failed else PREEMPTED if preempted else 3 if elsewhere else 0


def exec_run(run: Run, workdir: Path, allow_cpu: bool) -> int:
    """--exec: skip, resume or start one run in this process's allocation, holding its lock; returns the exit status.

    SIGTERM and SIGUSR1 are passed on to the run, and SIGINT as SIGTERM (a second SIGINT kills it); the run saves its
    checkpoint at the end of its step and exits 75. After SIGUSR1, SLURM's notice before the time limit (the file's
    --signal=B:USR1@...: B sends it to the batch shell, which `exec`s this process), the task requeues itself
    (`scontrol requeue`), and its next start resumes the run. After SIGTERM (scancel, a preemption) it does not: a
    requeue would undo a scancel, and SLURM requeues a preempted task itself where the partition says so."""
    lock = lock_run(run, workdir)
    status, path = run_status(run, workdir)
    if status == "done":
        os.close(lock)
        print(f"skip {run.run_id}: complete")
        return 0
    if "--no-cuda" not in run.flags and not allow_cpu:
        import torch  # here only: the other modes need no torch

        if not torch.cuda.is_available():
            raise UserError(f"--exec {run.run_id}: torch sees no GPU here (CUDA_VISIBLE_DEVICES="
                            f"{os.environ.get('CUDA_VISIBLE_DEVICES', 'unset')}); check the driver (nvidia-smi), the "
                            "job's --gres and CUDA_VISIBLE_DEVICES, or run on the CPU on purpose with --allow-cpu")
    received, child = [], []

    def relay(signum):
        if signum != signal.SIGINT:
            return signum
        return signal.SIGKILL if received.count(signal.SIGINT) > 1 else signal.SIGTERM

    def forward(signum, _frame):
        received.append(signum)
        for proc in child:
            proc.send_signal(relay(signum))

    previous = {s: signal.signal(s, forward) for s in STOP_SIGNALS}
    try:
        child.append(launch(run, workdir, lock, path if status == "resume" else None))
        if received:  # a signal came before the run existed
            child[0].send_signal(relay(received[-1]))
        code = child[0].wait()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        os.close(lock)  # before a requeue: the next start must find the lock free
    if code == 0:
        return 0
    if code != PREEMPTED and not (received and code < 0):  # killed after a signal: its last checkpoint stays
        return 128 - code if code < 0 else code
    status, path = run_status(run, workdir)
    resumes = f"it resumes from {path}" if status == "resume" else "it starts again (it had saved no checkpoint)"
    stopped = f"preempted: {run.run_id} stopped (exit {code}" + (
        f" after {signal.Signals(received[-1]).name})" if received else ")")
    job = slurm_job_id()
    if job is None:
        print(f"{stopped}; {resumes} on the next --exec", flush=True)
    elif signal.SIGUSR1 in received:
        try:
            requeue = subprocess.run(["scontrol", "requeue", job], capture_output=True, text=True)
            error = (requeue.stderr.strip() or f"exit {requeue.returncode}") if requeue.returncode else None
        except OSError as exc:
            error = str(exc)
        if error is None:
            print(f"{stopped}; requeued SLURM job {job}: {resumes}", flush=True)
        else:
            print(f"{stopped}; `scontrol requeue {job}` failed ({error}): submit the file again and {resumes}",
                  file=sys.stderr, flush=True)
    else:
        print(f"{stopped}; not requeued (scancel, or a preemption, which SLURM requeues itself where the partition "
              f"says so): submit the file again and {resumes}", flush=True)
    return PREEMPTED


def slurm_script(runs: list, args: Args, extra: list) -> str:
    """A job array with one case per run: the task calls this file with --exec, which skips, resumes or starts it."""
    workdir = Path(args.workdir).resolve()
    grid = [sys.executable, str(REPO / "benchmarks" / "paper_grid.py"), "--recipe", args.recipe,
            "--workdir", str(workdir), *(["--kitchen-env-id", args.kitchen_env_id] if args.kitchen_env_id else []),
            *(["--allow-cpu"] if args.allow_cpu else [])]
    lines = ["#!/bin/bash", f"#SBATCH --job-name=dit1dlnet-grid", f"#SBATCH --array=0-{len(runs) - 1}",
             "#SBATCH --gres=gpu:1", "#SBATCH --ntasks=1", f"#SBATCH --cpus-per-task={args.slurm_cpus}",
             f"#SBATCH --mem={args.slurm_mem}", f"#SBATCH --time={args.slurm_time}",
             f"#SBATCH --signal=B:USR1@{args.slurm_signal_s}", "#SBATCH --requeue", "#SBATCH --open-mode=append",
             f"#SBATCH --output={workdir}/logs/%x_%A_%a.out", *[f"#SBATCH {option}" for option in args.sbatch],
             f"# {len(runs)} runs of the paper's grid (--recipe {args.recipe}), written by benchmarks/paper_grid.py.",
             f"# {args.slurm_signal_s} s before its time limit, a task gets USR1 (B: this shell, which execs --exec):",
             "# its run saves its checkpoint and the task requeues itself to go on (its log appended to). Submit the",
             "# file again after a failure or a scancel: each task skips its run when complete and resumes it from",
             "# its checkpoint when interrupted. Each case's comment is its run's command.",
             "set -euo pipefail", f"cd {shlex.quote(str(workdir))}", 'case "$SLURM_ARRAY_TASK_ID" in']
    for index, run in enumerate(runs):
        lines.append(f"  # {shlex.join(command(run, workdir))}")
        lines.append(f"  {index}) exec {shlex.join(grid + ['--exec', run.run_id] + (['--', *extra] if extra else []))}"
                     " ;;")
    lines += ['  *) echo "no run for array task $SLURM_ARRAY_TASK_ID" >&2; exit 2 ;;', "esac", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    import tyro

    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1:] if "--" in argv else []  # passed through to every script
    args = tyro.cli(Args, args=argv[:argv.index("--")] if "--" in argv else argv)
    workdir = Path(args.workdir).resolve()
    try:
        modes = [m for m in ("dry_run", "check_data", "slurm", "local", "exec")
                 if getattr(args, m) not in (None, False)]
        if len(modes) != 1:
            raise UserError("pass one of --dry-run, --check-data, --slurm FILE, --local or --exec RUN_ID")
        if args.allow_cpu and not (args.exec or args.slurm):
            raise UserError("--allow-cpu is for --exec and --slurm; with --local, name a cpu slot (--gpus cpu)")
        runs = select(build_grid(args.recipe, args.kitchen_env_id, extra), args.filter)
        if args.exec is not None:
            runs = [r for r in runs if r.run_id == args.exec]
            if not runs:
                raise UserError(f"--exec {args.exec} is no run of the grid (--recipe {args.recipe}); see --dry-run")
        if not runs:
            raise UserError("--filter selects no run")
        if args.check_data:
            check_data(runs, workdir, args.offline)
            raise SystemExit(0)
        if args.dry_run:
            statuses = [run_status(r, workdir) for r in runs]
            for run, (status, path) in zip(runs, statuses):
                if status != "done":
                    print(shlex.join(command(run, workdir, path if status == "resume" else None)))
            print(f"{len(runs)} runs: {sum(s == 'new' for s, _ in statuses)} to start, "
                  f"{sum(s == 'resume' for s, _ in statuses)} to resume, {sum(s == 'done' for s, _ in statuses)} "
                  f"complete; they start in {workdir}", file=sys.stderr)
            raise SystemExit(0)
        if not args.skip_data_check and not args.exec:
            missing = check_data(runs, workdir, args.offline, out=sys.stderr)
            if missing:
                raise UserError(f"the data of {', '.join(missing)} is missing; run the commands above (or "
                                f"`--check-data > prepare.sh`), then launch again, or pass --skip-data-check")
        if args.slurm:
            (workdir / "logs").mkdir(parents=True, exist_ok=True)
            Path(args.slurm).write_text(slurm_script(runs, args, extra))
            print(f"wrote {args.slurm}: {len(runs)} array tasks; submit it with `sbatch {args.slurm}`")
        elif args.local:
            slots = [s.strip() for s in args.gpus.split(",") if s.strip()]
            if not slots:
                raise UserError("--gpus names no slot; e.g. --gpus 0,1 or --gpus cpu")
            check_gpu_slots(runs, slots)
            raise SystemExit(run_local(runs, workdir, slots))
        else:  # --exec: one run, in this process's GPU allocation
            raise SystemExit(exec_run(runs[0], workdir, args.allow_cpu))
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2)
    except AlreadyRunning as exc:
        print(f"error: --exec {args.exec}: {exc}; wait for it, or stop it first", file=sys.stderr)
        raise SystemExit(3)
