"""Does a policy read the object's position from its observation? The first-action probe.

    python -m maniflow_envs.probe --task hammer --port 8000 --seeds 1000-1019 [--draws 4] \
        [--out probe.json]

At the first step of an episode every seed has the same proprioception, so only the point cloud
says where the object is, and MetaWorld's scripted expert moves towards it: its first action is
a function of the object's position. For each seed this resets the environment, asks the
policy server (one connection per seed, the observation history as the evaluation sends it)
for the first action chunk ``--draws`` times and averages the first action over the draws, and
computes the expert's first action for the same state; both are clipped to the env's [-1, 1].
It also reports the spread of the draws for one observation (``draw_std``), next to the spread
of the expert over seeds (``expert_std``): a policy that samples the marginal over the
demonstrations instead of reading the object shows a large spread over draws and little over
seeds.

Per channel (x, y, z of the hand's move) it reports the correlation over seeds between policy
and expert, the mean absolute error, and the slope of the least-squares fit of the policy's
action on the expert's (1: follows the expert fully; 0: the same action whatever the object's
position). A policy that reads the object in one axis but not another shows it here before any
rollout: on MetaWorld hammer, for instance, a policy can follow x (correlation 0.9) and not the
depth y (0.3, slope 0.5), and then succeeds only where the hammer lies near the demonstrations'
mean depth (docs/notes/metaworld.md, "Hammer: the policy follows the hammer in x, not in depth").
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from .client import PolicyClient
from .eval import ObservationHistory, history_length, json_safe


def _log(msg: str) -> None:
    print(f"[probe] {msg}", file=sys.stderr, flush=True)


def parse_seeds(text: str) -> list[int]:
    """``"1000-1019"`` or ``"0,3,7"`` -> the list of seeds."""
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-", 1))
            if hi < lo:
                raise ValueError
            return list(range(lo, hi + 1))
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--seeds must be FIRST-LAST or a comma-separated list, got {text!r}") from None


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m maniflow_envs.probe", description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", required=True, help="MetaWorld task, e.g. hammer")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--seeds", default="1000-1019", help="FIRST-LAST or a comma-separated list")
    ap.add_argument("--draws", type=int, default=4, help="requests per seed, averaged (noise draws)")
    ap.add_argument("--out", help="write the per-seed actions and the statistics as JSON here")
    return ap.parse_args(argv)


def statistics(expert: np.ndarray, policy: np.ndarray) -> dict:
    """Per channel of ``[seeds, channels]`` first actions: correlation (None where either side
    is constant), mean |error|, least-squares slope of policy on expert (None where the expert
    is constant), and both standard deviations."""
    out = {"correlation": [], "mean_abs_error": [], "slope": [], "expert_std": [], "policy_std": []}
    for c in range(expert.shape[1]):
        e, p = expert[:, c], policy[:, c]
        es, ps = float(e.std()), float(p.std())
        out["correlation"].append(float(np.corrcoef(e, p)[0, 1]) if es > 1e-6 and ps > 1e-6 else None)
        out["slope"].append(float(np.mean((e - e.mean()) * (p - p.mean())) / es**2) if es > 1e-6 else None)
        out["mean_abs_error"].append(float(np.abs(e - p).mean()))
        out["expert_std"].append(es)
        out["policy_std"].append(ps)
    return out


def probe(args: argparse.Namespace) -> dict:
    from .metaworld_pc import MetaWorldPointCloudEnv

    if args.draws <= 0:
        raise ValueError(f"--draws must be > 0 (got {args.draws})")
    seeds = parse_seeds(args.seeds)
    env = MetaWorldPointCloudEnv(args.task)
    rows = []
    try:
        for seed in seeds:
            obs = env.reset(seed)
            expert = np.clip(env.expert_action(obs["full_state"]), -1.0, 1.0)
            with PolicyClient(args.host, args.port) as client:
                history = ObservationHistory(history_length(client.metadata))
                history.reset(obs)
                request = history.request()
                firsts = [np.asarray(client.infer(request)["actions"], dtype=np.float64)[0]
                          for _ in range(args.draws)]
            draws = np.clip(np.array(firsts), -1.0, 1.0)
            policy = np.clip(np.mean(firsts, axis=0), -1.0, 1.0)
            rows.append({"seed": seed, "expert": expert.tolist(), "policy": policy.tolist(),
                         "draws": draws.tolist()})
    finally:
        env.close()
    e = np.array([r["expert"] for r in rows])[:, :3]
    p = np.array([r["policy"] for r in rows])[:, :3]
    spread = draw_spread(np.array([r["draws"] for r in rows])[:, :, :3])
    return {"task": args.task, "seeds": seeds, "draws": args.draws, "channels": ["x", "y", "z"],
            **statistics(e, p), "draw_std": spread, "per_seed": rows}


def draw_spread(draws: np.ndarray) -> list:
    """Per channel of ``[seeds, draws, channels]`` first actions: the standard deviation over
    the draws for one observation, averaged over seeds. Next to ``expert_std`` (the spread over
    seeds) it tells a sampler that follows the object (spread near 0, policy_std near
    expert_std) from one that draws from the marginal over the demonstrations whatever the
    observation (spread near expert_std, policy_std near 0)."""
    return [float(draws[:, :, c].std(axis=1).mean()) for c in range(draws.shape[2])]


def summary_line(r: dict) -> str:
    fmt = lambda v: "n/a" if v is None else f"{v:+.2f}"
    return (f"{r['task']} first action over {len(r['seeds'])} seeds: "
            + ", ".join(f"{ch}: corr {fmt(c)} slope {fmt(s)} |err| {m:.3f} spread {d:.3f}"
                        for ch, c, s, m, d in zip(r["channels"], r["correlation"], r["slope"],
                                                  r["mean_abs_error"], r["draw_std"])))


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        r = probe(args)
    except (ValueError, ConnectionError) as e:
        _log(str(e))
        return 2
    print(summary_line(r))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(json_safe(r), f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
