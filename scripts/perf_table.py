"""Prints the README's performance table from the benchmark JSON files under bench/.

    python scripts/perf_table.py [bench/sim_cuda_*.json ...]

With no arguments it uses the newest ``bench/sim_cuda_*.json`` that has MuJoCo Warp peer figures.
"""

from __future__ import annotations

import glob
import json
import os
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def table(path: str) -> str:
    with open(path) as f:
        report = json.load(f)
    rel = os.path.relpath(path, REPO)
    lines = [
        f"Card: {report['gpu']}; {report['date']}; `{report['command']}` -> `{rel}`. Agent-substeps per second,"
        f" dt = 1/480 s, {report['substeps_per_block']}-substep CUDA graphs; MuJoCo C on one CPU core:"
        f" {report.get('peer_mujoco_c_steps_per_s', float('nan')):,.0f} steps/s.",
        "",
        "| N | full substep (ours) | MuJoCo Warp, native muscles | ours / peer | physics only | muscle stages only |"
        " re-condition | GPU memory / agent |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in report["results"]:
        peer = r.get("peer_mujoco_warp_agent_substeps_per_s")
        lines.append(
            f"| {r['N']:,} | {r['agent_substeps_per_s'] / 1e6:.2f} M | "
            + (f"{peer / 1e6:.2f} M | {r['ratio_ours_to_peer']:.2f}x" if peer else "- | -")
            + f" | {r['physics_only_agent_substeps_per_s'] / 1e6:.2f} M | {r['muscles_only_agent_substeps_per_s'] / 1e6:.2f} M"
            f" | {r['recondition_agents']:,} agents in {r['recondition_ms']:.0f} ms"
            f" | {r.get('gpu_mem_bytes_per_agent', 0) / 1e3:.0f} kB |")
    return "\n".join(lines)


def main(argv=None):
    paths = (argv if argv is not None else sys.argv[1:])
    if not paths:
        candidates = sorted(glob.glob(os.path.join(REPO, "bench", "sim_cuda_*.json")), key=os.path.getmtime)
        with_peer = [p for p in candidates if "peer_mujoco_c_steps_per_s" in json.load(open(p))]
        paths = with_peer[-1:]
    for p in paths:
        print(table(p))


if __name__ == "__main__":
    main()
