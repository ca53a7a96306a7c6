"""Evidence for ``lowdim refine`` (issue 36, item 4): train one Stable-Baselines3 agent, refine
it with ``--post identity`` and ``--post lower-mesh`` over several seeds, and measure the agent
and every refined network the same way; writes ``docs/results/refine/<Task>/``.

Run it in an environment with lowdim, stable-baselines3 and torch (CPU is enough)::

    PYTHONPATH=src python tools/refine_evidence.py --task HalfCheetah            # everything
    PYTHONPATH=src python tools/refine_evidence.py --task HalfCheetah --stage train

Each stage skips what is already on disk (the SB3 zip, a finished refine folder, a measurement
JSON), so an interrupted run continues where it stopped. The heavy files live in
``runs/refine-evidence/<Task>/`` (ignored by git); the agent, the refined ``policy.npz`` files,
``results.csv`` and ``README.md`` are copied to ``docs/results/refine/<Task>/``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:  # this checkout's lowdim, as the subprocesses get it
    sys.path.insert(0, str(ROOT / "src"))

# the SB3 training run per task: algorithm, env-steps, settings (sized to a 2-core machine)
TRAIN = {
    "HalfCheetah": {
        "algo": "SAC",
        "gym_id": "HalfCheetah-v5",
        "timesteps": 40_000,
        "kwargs": {"learning_starts": 5_000, "policy_kwargs": {"net_arch": [64, 64]}},
        # HalfCheetah never terminates: only the authors' final-x rule can fail it
        "robust_profile": "authors",
    },
    "Hopper": {
        "algo": "SAC",
        "gym_id": "Hopper-v5",
        "timesteps": 40_000,
        "kwargs": {"learning_starts": 5_000, "policy_kwargs": {"net_arch": [64, 64]}},
        "robust_profile": "paper",  # failure = the episode terminated early
    },
}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def lowdim(*args: str, json_out: bool = True) -> dict | None:
    """Run ``python -m lowdim.cli ARGS`` with this interpreter; its JSON object, if asked."""
    cmd = [sys.executable, "-m", "lowdim.cli", *args]
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + env.get("PYTHONPATH", "")
    log("$ lowdim " + " ".join(args))
    out = subprocess.run(cmd, env=env, check=True, stdout=subprocess.PIPE, text=True).stdout
    return json.loads(out) if json_out else None


def train(task: str, work: Path) -> Path:
    path = work / f"sac_{task.lower()}.zip"
    meta = work / "train.json"
    if path.is_file() and meta.is_file():
        log(f"train: {path} exists, kept")
        return path
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC

    torch.set_num_threads(1)
    spec = TRAIN[task]
    env = gym.make(spec["gym_id"])
    model = SAC("MlpPolicy", env, seed=0, verbose=0, **spec["kwargs"])
    log(f"train: {spec['algo']} on {spec['gym_id']}, {spec['timesteps']} env-steps")
    t0 = time.time()
    model.learn(spec["timesteps"])
    wall = time.time() - t0
    work.mkdir(parents=True, exist_ok=True)
    model.save(path)
    meta.write_text(json.dumps({**spec, "wall_s": wall, "seed": 0}, indent=1) + "\n")
    log(f"train: done in {wall:.0f} s -> {path}")
    return path


# the refinement: ARS V2-t over every parameter of the actor, N directions, top b
# step size and noise below lowdim's defaults (0.02, 0.025): with the defaults the perturbed
# copies of this agent lost ~1,000 of its ~2,400 return and the refined return swung widely in
# a 25-epoch trial; 0.01 and 0.01 climbed steadily in the same trial
REFINE = {
    "directions": 8,
    "top": 4,
    "step_size": 0.01,
    "noise": 0.01,
    "epochs": 120,
    "seeds": [0, 1, 2, 3, 4],
}
POSTS = ("identity", "lower-mesh")
RETURN_EPISODES, DIM_EPISODES, DIM_STEPS = 50, 5, 10_000
ROBUST = {"disturbance": "push", "episodes": 10, "steps": 10_000, "copies": 5}
METRICS = [  # (column, what, source)
    ("return_mean", "return, mean over 50 initial conditions (1,000 steps)", "ret"),
    ("return_std", "return, std over the same 50 initial conditions", "ret"),
    ("return_min", "return, worst of the 50", "ret"),
    ("lower_mean", "lower mesh dimension (5 x 10,000 steps)", "dim"),
    ("upper_mean", "upper mesh dimension", "dim"),
    ("correlation_mean", "correlation dimension", "dim"),
    ("mle_mean", "MLE (Levina-Bickel) dimension", "dim"),
    ("failure_rate", "failure rate under pushes at the calibrated level", "rob"),
]


def refine_all(task: str, work: Path, agent: Path, epochs: int, seeds: list[int]) -> dict:
    done = {}
    for post in POSTS:
        for seed in seeds:
            out = work / f"{post}-s{seed}"
            result = out / "refine.json"
            if result.is_file():
                done[(post, seed)] = json.loads(result.read_text())
                continue
            if out.exists():  # interrupted: continue it
                args = ["--resume", "--out", str(out)]
            else:
                args = [
                    str(agent),
                    "--env",
                    task,
                    "--post",
                    post,
                    "--seed",
                    str(seed),
                    "--out",
                    str(out),
                ]
            cmd = ["refine", *args, "--epochs", str(epochs), "--no-progress", "--json"]
            if not out.exists():
                for opt in ("directions", "top", "step_size", "noise"):
                    cmd += ["--" + opt.replace("_", "-"), str(REFINE[opt])]
            t0 = time.time()
            r = lowdim(*cmd)
            r["command_wall_s"] = time.time() - t0
            result.write_text(json.dumps(r, indent=1) + "\n")
            log(
                f"refine {post} s{seed}: return {r['first_policy_return']:.0f} -> "
                f"{r['policy_return']:.0f} in {r['command_wall_s']:.0f} s"
            )
            done[(post, seed)] = r
    return done


def measure(work: Path, name: str, policy: Path, task: str) -> dict:
    path = work / "measure" / f"{name}.json"
    if path.is_file():
        return json.loads(path.read_text())
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    ret = lowdim(
        "evaluate",
        str(policy),
        "--env",
        task,
        "--episodes",
        str(RETURN_EPISODES),
        "--steps",
        "1000",
        "--seed",
        "0",
        "--json",
    )
    dim = lowdim(
        "evaluate",
        str(policy),
        "--env",
        task,
        "--episodes",
        str(DIM_EPISODES),
        "--steps",
        str(DIM_STEPS),
        "--seed",
        "0",
        "--json",
    )
    out = {"ret": ret, "dim": dim, "wall_s": time.time() - t0}
    path.write_text(json.dumps(out, indent=1) + "\n")
    log(
        f"measure {name}: return {ret['return_mean']:.0f} +- {ret['return_std']:.0f}, "
        f"lower {dim['lower_mean']:.2f}, {out['wall_s']:.0f} s"
    )
    return out


def robustness(work: Path, task: str, agent: Path, groups: dict[str, list[Path]]) -> dict:
    """Calibrate pushes on the agent (``copies`` x ``episodes`` episodes, seeds 0..copies-1),
    then measure each group at that level beside the same agent episodes: candidate i runs
    with seed i, as agent copy i does, so agent and refined policy see the same pushes."""
    path = work / "measure" / "robustness.json"
    if path.is_file():
        return json.loads(path.read_text())
    base = [str(agent)] * ROBUST["copies"]
    common = [
        "--env",
        task,
        "--profile",
        TRAIN[task]["robust_profile"],
        "--disturbance",
        ROBUST["disturbance"],
        "--episodes",
        str(ROBUST["episodes"]),
        "--steps",
        str(ROBUST["steps"]),
        "--no-progress",
        "--json",
    ]
    out: dict = {}
    level = None
    t0 = time.time()
    for name, cands in groups.items():
        cand = [str(c) for c in cands]
        extra = [] if level is None else ["--level", repr(level)]
        r = lowdim("robustness", "--baseline", *base, "--candidate", *cand, *common, *extra)
        level = r["level"]
        out[name] = r
        log(
            f"robustness {name}: level {level:.4g}, agent {r['baseline_failure_rate']:.2f}, "
            f"refined {r['candidate_failure_rate']:.2f}"
        )
    out["wall_s"] = time.time() - t0
    path.write_text(json.dumps(out, indent=1) + "\n")
    return out


RULE = {
    "authors": (
        "failure = final x below 0.85 x the policy's undisturbed mean, the only rule under which "
        "HalfCheetah can fail; that profile runs the v4 model, which for HalfCheetah steps as v5 "
        "does, and holds each push until the next"
    ),
    "paper": "failure = the episode terminated early (Gymnasium v5)",
}


def t_interval(x: list[float]) -> tuple[float, float, float]:
    from scipy import stats

    a = np.asarray(x, dtype=float)
    m = float(a.mean())
    if a.size < 2 or not np.isfinite(a).all():
        return m, float("nan"), float("nan")
    h = float(stats.t.ppf(0.975, a.size - 1) * a.std(ddof=1) / np.sqrt(a.size))
    return m, m - h, m + h


def value(meas: dict, rob: float | None, key: str, src: str) -> float:
    if src == "rob":
        return float("nan") if rob is None else float(rob)
    if key == "return_min":
        return float(min(meas["ret"]["returns"]))
    v = meas[src].get(key)
    return float("nan") if v is None else float(v)


def fmt(v: float, key: str) -> str:
    if not np.isfinite(v):
        return "n/a"
    if key.startswith("return"):
        return f"{v:,.0f}"
    return f"{v:.3f}" if key == "failure_rate" else f"{v:.2f}"


def ci(t: tuple[float, float, float], key: str) -> str:
    m, lo, hi = t
    sign = "+" if m >= 0 else ""
    return f"{sign}{fmt(m, key)} [{fmt(lo, key)}, {fmt(hi, key)}]"


def report(
    task: str,
    work: Path,
    dest: Path,
    agent: Path,
    seeds: list[int],
    epochs: int,
    refined: dict,
    meas: dict,
    rob: dict,
) -> None:
    import csv

    train_meta = json.loads((work / "train.json").read_text())
    kw = train_meta["kwargs"]
    dest.mkdir(parents=True, exist_ok=True)
    # agent copy i ran with seed i, as the refined network of seed i did: paired by seed
    agent_copy = rob[POSTS[0]]["baseline_failure_rate_per_policy"]
    rob_rates = {"agent": float(np.mean(agent_copy))}
    for post in POSTS:
        for i, s in enumerate(seeds):
            rob_rates[f"{post}-s{s}"] = rob[post]["candidate_failure_rate_per_policy"][i]
    rows = []
    names = ["agent"] + [f"{p}-s{s}" for p in POSTS for s in seeds]
    for name in names:
        post, seed = ("none (SB3 agent)", "") if name == "agent" else name.rsplit("-s", 1)
        row = {
            "policy": name,
            "post": post,
            "seed": seed,
            "epochs": 0 if name == "agent" else epochs,
        }
        for key, _, src in METRICS:
            row[key] = value(meas[name], rob_rates.get(name), key, src)
        row["refine_wall_s"] = (
            "" if name == "agent" else round(refined[(post, int(seed))]["wall_s"], 1)
        )
        rows.append(row)
    with open(dest / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    by = {r["policy"]: r for r in rows}
    a = by["agent"]
    lines = []
    head = "| metric | SB3 agent | " + " | ".join(f"{p} (mean of {len(seeds)})" for p in POSTS)
    head += " | " + " | ".join(f"{p} - agent" for p in POSTS) + f" | {POSTS[1]} - {POSTS[0]} |"
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    verdicts = []
    for key, what, _ in METRICS:
        cells = [what, fmt(a[key], key)]
        diffs = {}
        for p in POSTS:
            vals = [by[f"{p}-s{s}"][key] for s in seeds]
            cells.append(fmt(float(np.mean(vals)), key))
            ref = [agent_copy[i] for i in range(len(seeds))] if key == "failure_rate" else None
            diffs[p] = t_interval(
                [v - (a[key] if ref is None else ref[i]) for i, v in enumerate(vals)]
            )
        cells += [ci(diffs[p], key) for p in POSTS]
        between = t_interval(
            [by[f"{POSTS[1]}-s{s}"][key] - by[f"{POSTS[0]}-s{s}"][key] for s in seeds]
        )
        cells.append(ci(between, key))
        lines.append("| " + " | ".join(cells) + " |")
        verdicts.append((key, what, diffs, between))
    table = "\n".join(lines)
    # plain statements: resolved (interval excludes 0) or not
    better_low = {
        "return_std",
        "lower_mean",
        "upper_mean",
        "correlation_mean",
        "mle_mean",
        "failure_rate",
    }
    said = []
    for key, what, diffs, between in verdicts:
        parts = []
        for label, (m, lo, hi) in [
            *((f"{p} - agent", d) for p, d in diffs.items()),
            (f"{POSTS[1]} - {POSTS[0]}", between),
        ]:
            if not np.isfinite(lo):
                parts.append(f"{label}: no interval")
                continue
            if lo > 0 or hi < 0:
                good = (m < 0) if key in better_low else (m > 0)
                verdict = "better" if good else "worse"
                if label.endswith(POSTS[0]):
                    verdict = f"{POSTS[1]} {verdict}"
            else:
                verdict = "no change resolved"
            parts.append(f"{label} {ci((m, lo, hi), key)}, **{verdict}**")
        said.append(f"- {what}: " + "; ".join(parts) + ".")
    r0 = refined[(POSTS[0], seeds[0])]
    level = rob[POSTS[0]]["level"]
    walls = [r["wall_s"] for r in refined.values()]
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(
            line.split(":", 1)[1].strip()
            for line in open("/proc/cpuinfo")
            if line.startswith("model name")
        )
    except (OSError, StopIteration):
        pass
    if (dest / agent.name).is_file():
        agent_file = f"`{agent.name}`: the SB3 agent (`SAC.load` reads it)."
    else:
        agent_file = (
            f"`agent.npz`: the agent's actor as lowdim's MLP `.npz` (`{agent.name}`, "
            f"{agent.stat().st_size // 1000} KB with its critics and optimizer states, is not "
            "committed; the script checked that `agent.npz` gives the zip's 50 returns exactly)."
        )
    prof = TRAIN[task]["robust_profile"]
    ran = [
        f"1. **The agent**: Stable-Baselines3 {train_meta['algo']} on `{train_meta['gym_id']}`, "
        f"{train_meta['timesteps']:,} env-steps (`learning_starts` {kw['learning_starts']:,}, "
        f"actor and critics `net_arch` {kw['policy_kwargs']['net_arch']}, ReLU, seed 0, one "
        f"torch thread): **{train_meta['wall_s'] / 60:.1f} minutes** of training.",
        f"2. **Refinement**: `lowdim refine {agent.name} --env {task} --post POST --seed S "
        f"--epochs {epochs} --directions {REFINE['directions']} --top {REFINE['top']} "
        f"--step-size {REFINE['step_size']} --noise {REFINE['noise']}` (every parameter of the "
        "actor, 1,000-step rollouts, transient 200; the step size and noise are below the "
        "defaults, 0.02 and 0.025, after a 25-epoch trial on HalfCheetah in which the "
        "defaults' perturbed copies lost ~1,000 of the agent's return and the refined return "
        "swung widely), POST "
        f"in {', '.join(POSTS)}, S in {', '.join(map(str, seeds))}: {len(walls)} refinements, "
        f"{np.mean(walls):.0f} s each on average ({sum(walls) / 60:.1f} minutes in all, "
        f"{r0['timesteps']:,} env-steps each).",
        "3. **Measurements**, the same for the agent and each refined network (`lowdim "
        "evaluate --seed 0`: every policy sees the same initial conditions): returns over "
        f"{RETURN_EPISODES} initial conditions of 1,000 steps (`--episodes {RETURN_EPISODES} "
        f"--steps 1000`); dimensions on {DIM_EPISODES} episodes of {DIM_STEPS:,} steps "
        f"(`--episodes {DIM_EPISODES} --steps {DIM_STEPS}`); failures under pushes (`lowdim "
        f"robustness --profile {prof} --disturbance push --episodes {ROBUST['episodes']} "
        f"--steps {ROBUST['steps']}`, {RULE[prof]}), the level calibrated on the agent "
        f"({ROBUST['copies']} x {ROBUST['episodes']} episodes, seeds 0-{ROBUST['copies'] - 1}) "
        f"to **{level:.4g} N** (agent failure rate {rob_rates['agent']:.2f}); the refined "
        "network of seed i runs with the agent copy i's seed, so both see the same pushes.",
    ]
    cal = rob[POSTS[0]]
    if cal.get("converged") is False:
        levels = [p[0] for p in cal["probes"]]
        rates = [p[1] for p in cal["probes"]]
        ran.append(
            f"   **The push calibration did not converge**: over {len(levels)} probes from "
            f"{min(levels):.3g} to {max(levels):.3g} N the agent's failure rate stayed between "
            f"{min(rates):.2f} and {max(rates):.2f}, never near the target "
            f"{cal['target']:.2f} +- {cal['tolerance']:.2f}; the level used is the first probe, "
            f"{level:.3g} N. The failure rates in the table therefore do not measure push "
            "robustness (see Reading)."
        )
    revisit = [n for n in names if (meas[n]["dim"].get("revisiting_episodes") or 0) > 0]
    if revisit:
        ran.append(
            "   Revisiting trajectories (`revisiting_episodes` > 0 in `lowdim evaluate`: the "
            "long rollouts return to states already visited, a periodic orbit): "
            + ", ".join(
                f"{n} ({meas[n]['dim']['revisiting_episodes']} of {DIM_EPISODES})" for n in revisit
            )
            + "; their MLE reads 0 and their mesh and correlation dimensions describe the orbit."
        )
    ran_text = "\n".join(
        textwrap.fill(x, 96, subsequent_indent="   ", break_on_hyphens=False) for x in ran
    )
    said_text = "\n".join(
        textwrap.fill(x, 96, subsequent_indent="  ", break_on_hyphens=False) for x in said
    )
    readme = f"""# `lowdim refine` on {task}: an SB3 agent before and after random search

Made by `tools/refine_evidence.py --task {task}` (issue 36, item 4) on {time.strftime("%Y-%m-%d")},
on a {os.cpu_count()}-core {cpu} shared with another long experiment (load average about 4;
everything ran under `nice -n 10`). Rerun: `PYTHONPATH=src python tools/refine_evidence.py
--task {task}` in an environment with stable-baselines3 and torch (CPU).

## What was run

{ran_text}

## Results

Columns: the agent's value (one network, one measurement), the mean over the {len(seeds)}
refinement seeds, and the 95% t intervals ({len(seeds) - 1} degrees of freedom) of the per-seed
differences from the agent and between the two posts (paired by seed). The intervals cover the
spread between refinement seeds only: the agent is one fixed network, measured once on the same
initial conditions. Per-policy values: `results.csv`.

{table}

What the intervals say (better / worse: the 95% interval excludes 0; an interval that includes 0
is no evidence of a change; lower is better for the spread, the dimensions and the failure rate,
higher for the returns). The failure-rate differences pair refined seed i with the agent's
episodes of seed i.

{said_text}

## Files

- {agent_file}
- `refined/POST-sS/`: `policy.npz` (lowdim's MLP `.npz`), `config.json`, `metrics.csv`.
- `results.csv`: one row per policy; `measurements.json`: every `lowdim evaluate` and
  `lowdim robustness` JSON object this table was made from; `train.json`: the SB3 settings.
"""
    # a hand-written "## Reading" section (what the numbers mean) survives a rerun
    old = (dest / "README.md").read_text() if (dest / "README.md").is_file() else ""
    if "\n## Reading\n" in old:
        kept = old.split("\n## Reading\n", 1)[1].split("\n## Files\n", 1)[0]
        readme = readme.replace("\n## Files\n", "\n## Reading\n" + kept + "\n## Files\n", 1)
    (dest / "README.md").write_text(readme)
    log(f"wrote {dest / 'README.md'}")
    print(table)


def copy_small(
    task: str, work: Path, dest: Path, agent: Path, seeds: list[int], meas: dict, rob: dict
):
    dest.mkdir(parents=True, exist_ok=True)
    if agent.stat().st_size < 200_000:
        shutil.copy2(agent, dest / agent.name)
    else:  # the actor alone, as lowdim's MLP .npz (the zip also holds critics and optimizers)
        from lowdim.policies import load_any_policy

        load_any_policy(agent).save(dest / "agent.npz", root=dest)
        check = lowdim(
            *("evaluate", str(dest / "agent.npz"), "--env", task, "--seed", "0", "--json"),
            *("--episodes", str(RETURN_EPISODES), "--steps", "1000"),
        )
        same = check["returns"] == meas["agent"]["ret"]["returns"]
        log(f"agent.npz returns {'equal' if same else 'DIFFER from'} the zip's")
        if not same:
            raise SystemExit("agent.npz does not act as the SB3 zip does")
    shutil.copy2(work / "train.json", dest / "train.json")
    for post in POSTS:
        for s in seeds:
            src, dst = work / f"{post}-s{s}", dest / "refined" / f"{post}-s{s}"
            dst.mkdir(parents=True, exist_ok=True)
            for f in ("policy.npz", "config.json", "metrics.csv"):
                shutil.copy2(src / f, dst / f)
            cfg = json.loads((dst / "config.json").read_text())
            cfg["policy"] = agent.name  # not this machine's absolute path
            (dst / "config.json").write_text(json.dumps(cfg, indent=1) + "\n")
    (dest / "measurements.json").write_text(
        json.dumps({"evaluate": meas, "robustness": rob}, indent=1) + "\n"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="HalfCheetah", choices=sorted(TRAIN))
    ap.add_argument("--stage", default="all", choices=["all", "train", "refine", "measure"])
    ap.add_argument("--epochs", type=int, default=REFINE["epochs"])
    ap.add_argument("--seeds", type=int, default=len(REFINE["seeds"]), help="seeds 0..K-1")
    a = ap.parse_args()
    seeds = list(range(a.seeds))
    work = ROOT / "runs" / "refine-evidence" / a.task
    dest = ROOT / "docs" / "results" / "refine" / a.task
    work.mkdir(parents=True, exist_ok=True)
    agent = train(a.task, work)
    if a.stage == "train":
        return
    refined = refine_all(a.task, work, agent, a.epochs, seeds)
    if a.stage == "refine":
        return
    meas = {"agent": measure(work, "agent", agent, a.task)}
    for post in POSTS:
        for s in seeds:
            name = f"{post}-s{s}"
            meas[name] = measure(work, name, work / name, a.task)
    groups = {post: [work / f"{post}-s{s}" for s in seeds] for post in POSTS}
    rob = robustness(work, a.task, agent, groups)
    copy_small(a.task, work, dest, agent, seeds, meas, rob)
    report(a.task, work, dest, agent, seeds, a.epochs, refined, meas, rob)


if __name__ == "__main__":
    main()
