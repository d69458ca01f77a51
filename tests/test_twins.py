"""The twin test: every top-level definition that two scripts share by name is the same text in both, unless this
file's allow-lists say why it differs.

The scripts are copies of each other on purpose (one file per method and benchmark family, CleanRL style), so that a
fix in one must be made in its twins. Compared: functions, classes, module-level constants and the `__main__`
training loop, for every pair of scripts: the three methods of a family, and the same method across families.
"""
import ast
import io
import itertools
import tokenize

import pytest

from conftest import REPO

# script -> (benchmark family, method)
SCRIPTS = {
    "dit1dlnet_pusht": ("pusht", "dit1dlnet"),
    "diffusion_policy_unet": ("pusht", "unet"),
    "diffusion_bc": ("pusht", "dbc"),
    "dit1dlnet_robomimic": ("robomimic", "dit1dlnet"),
    "diffusion_policy_unet_robomimic": ("robomimic", "unet"),
    "diffusion_bc_robomimic": ("robomimic", "dbc"),
    "dit1dlnet_kitchen": ("kitchen", "dit1dlnet"),
    "diffusion_policy_unet_kitchen": ("kitchen", "unet"),
    "diffusion_bc_kitchen": ("kitchen", "dbc"),
    "bc_rnn": ("pusht", "bc_rnn"),
}
METHODS = {"dit1dlnet", "unet", "dbc", "bc_rnn"}
FAMILIES = {"pusht", "robomimic", "kitchen"}

# Definitions that differ between benchmark families (for the same method): name -> (families whose copy differs
# from the others' (a pair may differ when it involves one of them), why).
FAMILY_SPECIFIC = {
    "Args": (FAMILIES, "each family has its own data and evaluation flags"),
    "ARCH_KEYS": (FAMILIES, "Push-T's obs_type, robomimic's env_id and obs_keys, Kitchen's env_id and action_space"),
    "check_args": (FAMILIES, "each family's flags are checked"),
    "ENV_IDS": ({"kitchen"}, "robomimic's tasks vs Kitchen's datasets"),
    "make_env": (FAMILIES, "gym-pusht vs robosuite vs FrankaKitchen-v1"),
    "env_to_policy_action": ({"kitchen"}, "robomimic's 6D rotations vs Kitchen's joint targets or velocities"),
    "policy_to_env_action": ({"kitchen"}, "robomimic's 6D rotations vs Kitchen's joint targets or velocities"),
    "locate_dataset": (FAMILIES, "each family's dataset paths and error messages"),
    "download_dataset": (FAMILIES, "pusht.zip vs one robomimic HDF5 file"),
    "load_dataset": (FAMILIES, "zarr replay buffer vs robomimic HDF5 vs Minari HDF5"),
    "load_checkpoint": ({"pusht"}, "a robomimic or Kitchen checkpoint also carries the env_args its env is built "
                                   "from"),
    "log_evaluation": ({"kitchen"}, "Kitchen also logs p1..p7 and Diffusion Policy's tasks / 7"),
    "evaluate": (FAMILIES, "the simulator: vectorized gym-pusht in-process vs robosuite or kitchen envs in "
                           "gymnasium's AsyncVectorEnv, and Kitchen's p1..p7"),
    "__main__": ({"pusht"}, "robomimic and Kitchen build their evaluation env from the dataset's (or checkpoint's) "
                            "env_args"),
}
# Definitions that differ between methods: name -> (methods whose copy differs, in which families, why).
METHOD_SPECIFIC = {
    "Args": (METHODS, FAMILIES, "each network has its own flags, and DiffusionBC its Table A1 recipe"),
    "ARCH_KEYS": (METHODS, FAMILIES, "each network's architecture flags"),
    "check_args": (METHODS, FAMILIES, "each network's flags are checked"),
    "build_model": (METHODS, FAMILIES, "the network itself"),
    "DDPM": ({"dbc"}, FAMILIES, "DiffusionBC's sampler adds Diffusion-X, extra denoising passes at k = 0"),
    "evaluate": ({"dbc", "bc_rnn"}, FAMILIES, "DiffusionBC's one-action chunk starts at the newest observation, and "
                                              "it samples with Diffusion-X; on robomimic it may execute delta "
                                              "actions; BC-RNN acts once per step from a carried LSTM state"),
    "load_dataset": ({"dbc"}, {"robomimic"}, "DiffusionBC on robomimic reads delta or absolute actions "
                                             "(--action-space, Table A1: Vel)"),
    "training_windows": ({"dbc", "bc_rnn"}, FAMILIES, "DiffusionBC's window holds the observations, then its one "
                                                      "action; BC-RNN's is robomimic's sequence, padded after the end"),
    "window_tensors": ({"dbc", "bc_rnn"}, FAMILIES, "DiffusionBC's actions start at the newest observation of the "
                                                    "window; BC-RNN takes one observation and one action per frame"),
    "load_checkpoint": ({"bc_rnn"}, FAMILIES, "BC-RNN's checkpoint has no EMA and no learning-rate schedule"),
    "__main__": ({"bc_rnn"}, FAMILIES, "BC-RNN trains by the GMM's likelihood with a constant learning rate and "
                                       "evaluates its trained weights: no DDPM, schedule or EMA"),
}


def definitions(text: str) -> dict:
    """Top-level name -> source text (with its decorators): functions, classes, assignments to plain names, and the
    __main__ block."""
    lines = text.splitlines(keepends=True)

    def source(node):
        first = min([node.lineno] + [d.lineno for d in getattr(node, "decorator_list", [])])
        return "".join(lines[first - 1:node.end_lineno])

    found = {}
    for node in ast.parse(text).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            found[node.name] = source(node)
        elif isinstance(node, ast.Assign) and all(isinstance(t, ast.Name) for t in node.targets):
            for target in node.targets:
                found[target.id] = source(node)
        elif isinstance(node, ast.If) and "__name__" in ast.unparse(node.test):
            found["__main__"] = source(node)
    return found


def may_differ(name: str, a: str, b: str) -> bool:
    (family_a, method_a), (family_b, method_b) = SCRIPTS[a], SCRIPTS[b]
    if family_a != family_b and name in FAMILY_SPECIFIC:
        families, _ = FAMILY_SPECIFIC[name]
        if {family_a, family_b} & families:
            return True
    if method_a != method_b and name in METHOD_SPECIFIC:
        methods, families, _ = METHOD_SPECIFIC[name]
        return bool({method_a, method_b} & methods) and bool({family_a, family_b} & families)
    return False


def compared_pairs(defs: dict) -> list:
    """(name, script a, script b) for every shared definition that must be identical."""
    return [(name, a, b) for a, b in itertools.combinations(defs, 2)
            for name in sorted(defs[a].keys() & defs[b].keys()) if not may_differ(name, a, b)]


def differences(defs: dict, only: str = None) -> list:
    """The compared definitions (or those named `only`) whose two copies are not the same text."""
    return [(name, a, b) for name, a, b in compared_pairs(defs)
            if (only is None or name == only) and defs[a][name] != defs[b][name]]


@pytest.fixture(scope="module")
def defs():
    return {script: definitions((REPO / f"{script}.py").read_text()) for script in SCRIPTS}


def test_every_shared_definition_is_identical_unless_allowed(defs):
    found = differences(defs)
    assert not found, "twins differ (fix every copy, or add the name to an allow-list with its reason): " + ", ".join(
        f"{name} in {a} vs {b}" for name, a, b in found)
    # what the test covers: every name two scripts share is compared somewhere, unless allow-listed for all pairs
    compared = {name for name, _, _ in compared_pairs(defs)}
    shared = {name for a, b in itertools.combinations(defs, 2) for name in defs[a].keys() & defs[b].keys()}
    assert shared - compared <= {"Args", "ARCH_KEYS", "check_args"}
    for must in ("DDPM", "Normalizer", "make_windows", "save_checkpoint", "load_checkpoint", "summarize",
                 "evaluate", "initial_states", "dp_initial_state", "block_keypoints", "check_run_args",
                 "check_resumable", "DiT1dLnet", "DiTBlock", "ChiResidualBlock", "RobosuiteEnv", "EpisodeGuard",
                 "vector_call", "take_errors", "record_frames", "describe", "REPLY_TIMEOUT_S", "make_env",
                 "make_eval_env", "load_robomimic_hdf5", "__main__", "load_minari_hdf5", "task_metrics",
                 "data_roots", "read_array", "log_evaluation", "dataset_identity", "rotation_6d_to_matrix"):
        assert must in compared, must


def test_allow_lists_name_only_definitions_that_exist(defs):
    names = set().union(*defs.values())
    assert set(FAMILY_SPECIFIC) <= names and set(METHOD_SPECIFIC) <= names


def one_token_mutants(source: str):
    """Copies of `source` with one name, number or string token changed, at a few places across its body."""
    tokens = [t for t in tokenize.generate_tokens(io.StringIO(source).readline)
              if t.type in (tokenize.NAME, tokenize.NUMBER, tokenize.STRING) and t.string not in ("def", "class")]
    lines = source.splitlines(keepends=True)
    for token in (tokens[len(tokens) // 3], tokens[len(tokens) // 2], tokens[-1]):
        (row, col), (_, end) = token.start, token.end
        if token.end[0] != row:  # a multi-line string: change its first character instead
            end = col + 1
        line = lines[row - 1]
        new = "1" + token.string[:end - col] if token.type == tokenize.NUMBER else token.string[:end - col] + "_"
        yield "".join(lines[:row - 1]) + line[:col] + new + line[end:] + "".join(lines[row:])


def test_a_one_token_change_in_any_compared_definition_of_any_script_fails_the_test(defs):
    """The twin test's own check: mutate each compared definition of each script, in memory, one token at a time."""
    partners = {}  # (script, name) -> the scripts whose copy of name it must equal
    for name, a, b in compared_pairs(defs):
        partners.setdefault((a, name), []).append(b)
        partners.setdefault((b, name), []).append(a)
    caught = 0
    for (script, name), others in sorted(partners.items()):
        for mutant in one_token_mutants(defs[script][name]):
            assert mutant != defs[script][name]
            mutated = {**defs, script: {**defs[script], name: mutant}}
            assert any((name, *sorted((script, other), key=list(SCRIPTS).index)) in differences(mutated, name)
                       for other in others), (script, name)
            caught += 1
    assert caught > 500
