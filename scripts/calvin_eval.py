#!/usr/bin/env python3
"""CALVIN long-horizon evaluation of a GR-1 served by `gr1 serve`.

The protocol of bytedance/GR-1's evaluate_calvin.py and calvin_agent's evaluate_policy.py:
the first N of calvin_agent's `get_sequences(1000)` chains of 5 subtasks; per chain the env is
reset to the chain's initial condition (`get_env_state_for_initial_condition`), then for each
subtask the policy is reset, the instruction is `new_playtable_validation.yaml[subtask][0]`,
up to 360 steps are run, and the task oracle (`new_playtable_tasks.yaml`) decides success from
the subtask's start info and the current info; a chain stops at its first failure. It writes the
paper's Table 1 row (tasks completed in a row 1..5, average length) and per-task success rates
as JSON and Markdown (written atomically), and optionally rollout GIFs. Each finished chain is
appended to `chains.jsonl` in --out: an evaluation stopped and started again with the same
arguments goes on after its last finished chain. `--start` splits the chains across processes;
`--tasks` scores chains of the trained tasks only (see restricted_sequences); `--merge DIR...`
writes one report from the parts.

Needs a CALVIN checkout (mees/calvin, with mees/calvin_env installed from its git clone as its
README says, `pip install -e calvin_env`) and `pip install msgpack numpy websockets`. The
calvin_models requirements (torch, pytorch-lightning...) are not needed: the few modules the
evaluation helpers import but never use are stubbed. No dataset is needed for scene D.

    gr1 serve --model models/gr1-abcd --port 8000 &
    CALVIN_ROOT=~/calvin python3 scripts/calvin_eval.py --num-chains 20 --out eval/abcd
"""
import argparse
import json
import os
import sys
import time
import types
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from calvin_collect import ARTICULATED, atomic_write, evaluation_conditions  # noqa: E402
from gr1_client import Gr1Client, observation  # noqa: E402

EP_LEN = 360
NUM_SEQUENCES = 1000


def fnv1_32_seed0(text):
    """pyhash 0.9.3's fnv1_32(), which calvin seeds block placement with: FNV-1, 32 bit, seed 0,
    over the UTF-16-LE bytes of the string (pyhash no longer builds with current setuptools)."""
    h = 0
    for b in text.encode("utf-16-le"):
        h = (h * 16777619) & 0xFFFFFFFF
        h ^= b
    return h


def import_calvin_helpers():
    """calvin_agent.evaluation.utils imports torch, calvin_agent.models.mcil, calvin_agent.utils.utils
    and pyhash at the top but its evaluation helpers use none of them: stand-ins are put in
    sys.modules for the import only (a lasting torch stub would confuse scipy)."""
    added = []

    def stub(name, **attrs):
        if name in sys.modules:
            return
        try:
            __import__(name)
            return
        except Exception:
            pass
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        sys.modules[name] = m
        added.append(name)

    stub("torch", Tensor=type("Tensor", (), {}))
    stub("calvin_agent.models.mcil", MCIL=object)
    stub("calvin_agent.utils.utils", add_text=lambda *a, **k: None, format_sftp_path=lambda p: p)
    stub("pyhash", fnv1_32=lambda: fnv1_32_seed0)
    from calvin_agent.evaluation import utils

    for name in added:
        if name != "pyhash":
            del sys.modules[name]
    return utils


def load_sequences(cache, start, num_chains):
    """Chains start..start+num_chains of calvin_agent's `get_sequences(1000)` (cached)."""
    if cache and Path(cache).exists():
        seqs = json.loads(Path(cache).read_text())
    else:
        from calvin_agent.evaluation.multistep_sequences import get_sequences

        t = time.time()
        seqs = [[dict(state), list(chain)] for state, chain in get_sequences(NUM_SEQUENCES)]
        print(f"get_sequences({NUM_SEQUENCES}) took {time.time() - t:.0f} s", file=sys.stderr)
        if cache:
            Path(cache).parent.mkdir(parents=True, exist_ok=True)
            atomic_write(Path(cache), lambda f: f.write(json.dumps(seqs).encode()))
    return seqs[start : start + num_chains]


def restricted_sequences(task_list, num_sequences=NUM_SEQUENCES):
    """Chains of 5 of `task_list` only, drawn as calvin_agent's `get_sequences` draws its own:
    the same initial conditions, the same share of chains per condition, the same per-condition
    seeds and final seed-0 shuffle, and its feasibility rules (`valid_task`: each subtask's
    condition holds in the state the previous ones leave; no subtask twice). CALVIN also wants
    five different task categories; where `task_list` has fewer than five (the articulated tasks
    have three: slider, drawer, lights), that rule is relaxed to no category twice in a row."""
    from calvin_agent.evaluation import multistep_sequences as ms

    unknown = sorted(set(task_list) - set(ms.tasks))
    if unknown:
        raise SystemExit(f"--tasks: unknown CALVIN tasks {unknown}; expected names of new_playtable_tasks.yaml")
    distinct = len({ms.task_categories[t] for t in task_list}) >= 5

    def feasible(state, seq):
        for i, name in enumerate(seq):
            states = ms.valid_task(state, ms.tasks[name])
            if len(states) != 1:
                return False
            if not distinct and i and ms.task_categories[name] == ms.task_categories[seq[i - 1]]:
                return False
            state = states[0]
        return not distinct or len({ms.task_categories[n] for n in seq}) == len(seq)

    initial_states = evaluation_conditions()
    per_state = list(map(len, np.array_split(range(num_sequences), len(initial_states))))
    results = []
    with ms.temp_seed(0):
        for i, (state, n) in enumerate(zip(initial_states, per_state)):
            np.random.seed(i)
            found, tries = [], 0
            while len(found) < n:
                seq = list(np.random.choice(task_list, size=min(5, len(task_list)), replace=False))
                tries += 1
                if feasible(state, seq):
                    found.append(seq)
                elif tries > 100000:
                    raise SystemExit(f"--tasks: no feasible chain of {task_list} from {state}")
            results += [[state, seq] for seq in found]
        np.random.shuffle(results)
    return results
def make_env(calvin_env_root, dataset, egl, scene="D", depth=False):
    """The CALVIN environment: from a dataset's merged config, or scene A-D from calvin_env's own
    `conf/` (no dataset download needed)."""
    import hydra

    obs_space = {"rgb_obs": ["rgb_static", "rgb_gripper"], "depth_obs": ["depth_static", "depth_gripper"] if depth else [], "state_obs": ["robot_obs"], "actions": ["rel_actions"], "language": ["language"]}
    if dataset:
        from calvin_env.envs.play_table_env import get_env

        return get_env(Path(dataset) / "validation", obs_space=obs_space, show_gui=False)
    conf = Path(calvin_env_root) / "conf"
    overrides = [f"scene=calvin_scene_{scene}", "robot=panda_longer_finger", "cameras=static_and_gripper", "use_vr=false", f"env.use_egl={'true' if egl else 'false'}"]
    with hydra.initialize_config_dir(config_dir=str(conf), version_base=None):
        cfg = hydra.compose("config_data_collection", overrides=overrides)
    return hydra.utils.instantiate(cfg.env, show_gui=False, use_vr=False, use_scene_info=True)


def calvin_env_commit(env_root):
    """The calvin_env commit a score came from (its pinned submodule and its master score
    `turn_off_led` differently)."""
    import subprocess

    out = subprocess.run(["git", "-C", str(env_root), "rev-parse", "HEAD"], capture_output=True, text=True)
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def binarize(action):
    a = np.asarray(action, dtype=np.float64).reshape(7).copy()
    a[-1] = 1.0 if a[-1] > 0 else -1.0  # as GR-1's CalvinEnvWrapperRaw does
    return a


def save_gif(frames, path):
    from PIL import Image

    imgs = [Image.fromarray(f) for f in frames[::2]]
    imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=66, loop=0)


def success_in_a_row(results):
    """calvin_agent's count_success: the share of chains that completed at least k subtasks, k = 1..5."""
    n = max(len(results), 1)
    return [sum(r >= k for r in results) / n for k in range(1, 6)]


def wilson_interval(successes, attempts, z=1.959964):
    """The 95% Wilson score interval of a success rate (sound at the small counts a task gets)."""
    if attempts == 0:
        return [0.0, 1.0]
    p, n = successes / attempts, attempts
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return [float(max(0.0, centre - half)), float(min(1.0, centre + half))]


def bootstrap_interval(values, resamples=10000, seed=0):
    """The 95% percentile bootstrap interval of the mean, resampling chains (a fixed seed, so a
    report is reproducible)."""
    a = np.asarray(values, dtype=float)
    if len(a) == 0:
        return [0.0, 0.0]
    means = a[np.random.default_rng(seed).integers(0, len(a), (resamples, len(a)))].mean(axis=1)
    return [float(v) for v in np.percentile(means, [2.5, 97.5])]


def chain_scores(results, successes, attempts):
    """The report's score fields from the chain lengths and the per-task counts, with 95%
    intervals: a bootstrap over chains for Avg. Len., Wilson's for each task's rate."""
    return {
        "num_chains": len(results),
        "success_in_a_row": success_in_a_row(results),
        "avg_len": float(np.mean(results)),
        "avg_len_ci95": bootstrap_interval(results),
        "per_task": {t: successes[t] / attempts[t] for t in sorted(attempts)},
        "per_task_ci95": {t: wilson_interval(successes.get(t, 0), attempts[t]) for t in sorted(attempts)},
        "successes": dict(successes),
        "attempts": dict(attempts),
        "chain_lengths": results,
    }


def write_report(out, report):
    """results.json and results.md (the paper's Table 1 row and per-task success), atomically."""
    atomic_write(out / "results.json", lambda f: f.write(json.dumps(report, indent=2).encode()))
    sr, results = report["success_in_a_row"], report["chain_lengths"]
    successes, attempts = report["successes"], report["attempts"]
    span = ", ".join(f"{a}..{b}" for a, b in report["spans"]) if "spans" in report else f"{report['start']}..{report['start'] + len(results) - 1}"
    phrasings = report.get("instructions", "validation")
    if phrasings == "validation":
        phrasings = "new_playtable_validation.yaml's first (CALVIN's evaluation)"
    else:
        phrasings = "; ".join(f"{t}: \"{p}\"" for t, p in sorted(phrasings.items())) + " (--instructions; the others the validation ones)"
    md = [f"Chains: {report['chains']}, {span}", f"Instructions: {phrasings}"]
    known = report.get("server", {}).get("known_instructions", 0)
    if known:
        md.append(f"Policy: reads each prompt as the nearest of {known} known phrasings (gr1 serve --known-instructions)")
    md += ["", "| chains | 1 | 2 | 3 | 4 | 5 | Avg. Len. |", "| --- | --- | --- | --- | --- | --- | --- |"]
    md.append(f"| {len(results)} | " + " | ".join(f"{v * 100:.1f}%" for v in sr) + f" | {np.mean(results):.2f} |")
    lo, hi = report["avg_len_ci95"]
    md += ["", f"Avg. Len. {np.mean(results):.2f}, 95% interval [{lo:.2f}, {hi:.2f}] (bootstrap over the {len(results)} chains)"]
    md += ["", "| task | success | attempts | 95% interval (Wilson) |", "| --- | --- | --- | --- |"]
    for t in sorted(attempts):
        k, n = successes.get(t, 0), attempts[t]
        lo, hi = report["per_task_ci95"][t]
        md.append(f"| {t} | {k / n * 100:.1f}% ({k}/{n}) | {n} | {lo * 100:.0f}-{hi * 100:.0f}% |")
    md += ["", f"{report['steps']} steps: env {report['env_step_ms']:.1f} ms/step, policy (round trip) {report['policy_step_ms']:.1f} ms/step, wall {report['wall_s']:.0f} s"]
    atomic_write(out / "results.md", lambda f: f.write(("\n".join(md) + "\n").encode()))
    print("\n".join(md))


def merge(dirs, out):
    """One report from the results.json of evaluations that split the same chains with --start:
    they must score the same kind of chains in the same calvin_env, with servers that report the
    same metadata, and their chain ranges must not overlap. Step times are weighted by the steps
    each part timed; wall_s is the longest part (the parts ran side by side) and process_s their
    sum."""
    parts = []
    for d in dirs:
        path = Path(d) / "results.json"
        if not path.exists():
            raise SystemExit(f"--merge: {path} does not exist; expected a finished evaluation's folder")
        try:
            part = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise SystemExit(f"--merge: {path} is not JSON ({e})")
        missing = [k for k in ("chains", "start", "chain_lengths", "successes", "attempts", "steps", "env_step_ms", "policy_step_ms", "wall_s", "calvin_env_commit", "server") if k not in part]
        if missing:
            raise SystemExit(f"--merge: {path} lacks field(s) {', '.join(missing)}; expected calvin_eval.py's results.json")
        parts.append((path, part))
    parts.sort(key=lambda p: p[1]["start"])
    for _, part in parts:
        part.setdefault("instructions", "validation")
    first_path, first = parts[0]
    for path, part in parts[1:]:
        for field in ("chains", "calvin_env_commit", "server", "instructions"):
            if part[field] != first[field]:
                raise SystemExit(f"--merge: {path} field `{field}` is {part[field]!r}, but {first_path} has {first[field]!r}; expected the same evaluation split by --start")
    spans = [(p["start"], p["start"] + len(p["chain_lengths"]) - 1) for _, p in parts]
    for (path, _), (a, _), (_, b) in zip(parts[1:], spans[1:], spans[:-1]):
        if a <= b:
            raise SystemExit(f"--merge: {path} starts at chain {a}, inside the previous part (up to chain {b}); expected parts that do not overlap")
    results = [r for _, p in parts for r in p["chain_lengths"]]
    successes, attempts = Counter(), Counter()
    for _, p in parts:
        successes.update(p["successes"])
        attempts.update(p["attempts"])
    steps = sum(p["steps"] for _, p in parts)
    # Step times are per timed step (a resumed part timed only the chains it ran itself).
    timed = [p.get("timed_steps", p["steps"]) for _, p in parts]
    report = {
        "chains": first["chains"],
        "start": spans[0][0],
        "spans": spans,
        **chain_scores(results, successes, attempts),
        "wall_s": max(p["wall_s"] for _, p in parts),
        "process_s": sum(p["wall_s"] for _, p in parts),
        "env_step_ms": sum(p["env_step_ms"] * t for (_, p), t in zip(parts, timed)) / max(sum(timed), 1),
        "policy_step_ms": sum(p["policy_step_ms"] * t for (_, p), t in zip(parts, timed)) / max(sum(timed), 1),
        "steps": steps,
        "timed_steps": sum(timed),
        "calvin_env_commit": first["calvin_env_commit"],
        "instructions": first["instructions"],
        "server": first["server"],
        "parts": [str(path.parent) for path, _ in parts],
    }
    out.mkdir(parents=True, exist_ok=True)
    write_report(out, report)


def read_instructions(path):
    """The `--instructions` file: a JSON object of task name -> instruction, both non-empty
    strings. A SystemExit names the file and the entry that is wrong."""
    path = Path(path)
    try:
        value = json.loads(path.read_text())
    except OSError as e:
        raise SystemExit(f"--instructions: cannot read {path} ({e})")
    except json.JSONDecodeError as e:
        raise SystemExit(f"--instructions: {path} is not JSON ({e})")
    if not isinstance(value, dict) or not value:
        raise SystemExit(f"--instructions: {path} holds {type(value).__name__}; expected a non-empty object of task name -> instruction")
    for task, text in value.items():
        if not isinstance(text, str) or not text.strip():
            raise SystemExit(f"--instructions: {path} field `{task}` is {text!r}; expected a non-empty instruction")
    return value


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="ws://127.0.0.1:8000", help="the gr1 serve address")
    ap.add_argument("--calvin-root", default=os.environ.get("CALVIN_ROOT"), help="mees/calvin checkout (default $CALVIN_ROOT)")
    ap.add_argument("--calvin-env-root", default=None, help="mees/calvin_env checkout (default: the installed calvin_env)")
    ap.add_argument("--dataset", default=None, help="a CALVIN dataset root (uses validation/.hydra/merged_config.yaml); default: scene D from calvin_env's conf")
    ap.add_argument("--num-chains", type=int, default=NUM_SEQUENCES, help="how many of the 1000 evaluation chains (from --start)")
    ap.add_argument("--start", type=int, default=0, help="first chain (split the chains across processes: --start 0, --start 50, ...)")
    ap.add_argument("--tasks", default=None, help="restricted chains: comma-separated tasks (or `articulated`), drawn with CALVIN's feasibility rules instead of the official chains")
    ap.add_argument("--sequences-cache", default="eval/calvin_sequences_1000.json", help="cache of get_sequences(1000) (takes ~2 min to compute)")
    ap.add_argument("--instructions", default=None, help="JSON {task: instruction} replacing the validation instructions (unseen language)")
    ap.add_argument("--videos", type=int, default=0, help="write GIFs of the first K chains")
    ap.add_argument("--egl", action="store_true", help="render with EGL (closer to the dataset's OpenGL frames, 1.5-2x slower on a CPU)")
    ap.add_argument("--out", default="eval/calvin", help="output folder")
    ap.add_argument("--merge", nargs="+", metavar="DIR", default=None, help="write one report to --out from the folders of evaluations split with --start (runs no chain)")
    args = ap.parse_args()
    if args.merge:
        return merge(args.merge, Path(args.out))
    overrides = read_instructions(args.instructions) if args.instructions else None
    if not args.calvin_root:
        ap.error("set CALVIN_ROOT or pass --calvin-root")
    root = Path(args.calvin_root).expanduser()
    sys.path.insert(0, str(root / "calvin_models"))
    helpers = import_calvin_helpers()
    get_env_state_for_initial_condition = helpers.get_env_state_for_initial_condition
    import hydra
    from omegaconf import OmegaConf

    conf = root / "calvin_models" / "conf"
    task_oracle = hydra.utils.instantiate(OmegaConf.load(conf / "callbacks/rollout/tasks/new_playtable_tasks.yaml"))
    annotations = OmegaConf.load(conf / "annotations/new_playtable_validation.yaml")
    instructions = {task: str(annotations[task][0]) for task in annotations}
    if overrides:
        unknown = sorted(set(overrides) - set(instructions))
        if unknown:
            raise SystemExit(f"--instructions: {args.instructions} names task(s) {', '.join(unknown)}; expected tasks of new_playtable_validation.yaml")
        instructions.update(overrides)
    import calvin_env

    env_root = Path(args.calvin_env_root) if args.calvin_env_root else Path(calvin_env.__file__).resolve().parents[1]
    env = make_env(env_root, args.dataset, args.egl)
    if args.tasks:
        task_list = ARTICULATED if args.tasks == "articulated" else args.tasks.split(",")
        chains = restricted_sequences(task_list)[args.start : args.start + args.num_chains]
    else:
        chains = load_sequences(args.sequences_cache, args.start, args.num_chains)
    client = Gr1Client(args.url)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    results, attempts, successes = [], Counter(), Counter()
    env_s = policy_s = 0.0
    steps = 0  # every chain's, the resumed ones too
    timed_steps = 0  # this process's, which env_s and policy_s time
    start = time.time()
    # Each finished chain is appended to chains.jsonl; a stopped evaluation started again with
    # the same chains goes on after the last finished one.
    key = {"chains": args.tasks or "official", "start": args.start, "calvin_env_commit": calvin_env_commit(env_root)}
    if overrides:
        # Other phrasings are another evaluation: never resumed into the validation one.
        key["instructions"] = overrides
    progress = out / "chains.jsonl"
    finished = []
    if progress.exists():
        for line in progress.read_text().splitlines():
            row = json.loads(line)
            if row.get("key") != key:
                raise SystemExit(f"{progress}: field `key` is {row.get('key')}, expected {key}: another evaluation's progress; use another --out")
            finished.append(row)
        finished = finished[: len(chains)]
        for row in finished:
            results.append(row["done"])
            attempts.update(row["chain"][: row["done"] + (row["done"] < len(row["chain"]))])
            successes.update(row["chain"][: row["done"]])
            steps += row["steps"]
        if finished:
            print(f"{progress}: {len(finished)} chains done, going on", file=sys.stderr)
    for i, (state, chain) in enumerate(chains):
        if i < len(finished):
            continue
        chain_steps = steps
        robot_obs, scene_obs = get_env_state_for_initial_condition(state)
        env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        done = 0
        frames = []
        for subtask in chain:
            attempts[subtask] += 1
            obs = env.get_obs()
            start_info = env.get_info()
            ok = False
            for step in range(EP_LEN):
                t0 = time.time()
                reply = client.infer(observation(obs["rgb_obs"]["rgb_static"], obs["rgb_obs"]["rgb_gripper"], obs["robot_obs"], instructions[subtask], reset=step == 0))
                t1 = time.time()
                obs, _, _, info = env.step(binarize(reply["actions"][0]))
                t2 = time.time()
                policy_s += t1 - t0
                env_s += t2 - t1
                steps += 1
                timed_steps += 1
                if i < args.videos:
                    frames.append(obs["rgb_obs"]["rgb_static"])
                if task_oracle.get_task_info_for_set(start_info, info, {subtask}):
                    ok = True
                    break
            if not ok:
                break
            successes[subtask] += 1
            done += 1
        results.append(done)
        with open(progress, "a") as f:
            f.write(json.dumps({"key": key, "i": args.start + i, "chain": list(chain), "done": done, "steps": steps - chain_steps}) + "\n")
        if frames:
            save_gif(frames, out / f"chain_{i:04d}.gif")
        sr = success_in_a_row(results)
        print(f"chain {i + 1}/{len(chains)}: {done} | " + " ".join(f"{k + 1}:{v * 100:.1f}%" for k, v in enumerate(sr)) + f" | avg len {np.mean(results):.2f}", file=sys.stderr)

    report = {
        "chains": f"restricted to {','.join(task_list)}" if args.tasks else "official get_sequences(1000)",
        "start": args.start,
        **chain_scores(results, successes, attempts),
        "wall_s": time.time() - start,
        "env_step_ms": 1e3 * env_s / max(timed_steps, 1),
        "policy_step_ms": 1e3 * policy_s / max(timed_steps, 1),
        "steps": steps,
        "timed_steps": timed_steps,
        "calvin_env_commit": calvin_env_commit(env_root),
        "instructions": overrides or "validation",
        "server": {k: (v.decode() if isinstance(v, bytes) else v) for k, v in client.metadata.items() if not isinstance(v, (list, dict))},
    }
    write_report(out, report)
    client.close()


if __name__ == "__main__":
    main()
