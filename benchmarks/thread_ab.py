"""Thread settings by measurement: training and sampling with 1 and 2 torch intra-op threads (and 2 with OpenMP's
passive wait policy), perception with 1 and 2 perception threads, the sim camera's rendering with 1 and 2
llvmpipe threads; in alternation, on idle cores, beside the whole sim cell and beside a CPU hog (one busy process
per core).

    python -m benchmarks.thread_ab [--rounds 3] [--steps 60] [--regimes idle,cell,hog] [--threads 1,2,2p] \
        [--cell-skill SKILL]

With `--cell-skill` (a trained sim-cell skill, e.g. make demo's) it also measures detection (`KeypointDetector` on
6 rendered 640x480 views of the skill's task, after one warm-up) under $KALM_PERCEPTION_THREADS, and rendering (30
RGBD frames of the cell, MuJoCo on OSMesa) under $LP_NUM_THREADS (llvmpipe's rasteriser threads); the `p` variants
apply to torch only.

The "cell" regime runs the sim cell graph (`sim_cell.launch.yaml`: sim bridge rendering and publishing 640x480
RGBD at 30 Hz in real time, perception reading it, the policy, planner and executive idle) on `--cell-skill`, in a
DDS domain of its own, while the stages are measured.

Each measurement is a child process (torch's thread pools are per process) with KALM_TORCH_THREADS set; the
variants alternate within each round, so drift in the machine's load hits them alike. Training: `--steps` Diffuser
steps on 10 Meta-World drawer-open demos (collected once); sampling: 16 candidates x 10 calls with the default
DDIM steps on a policy trained once. Prints a markdown table (median wall and CPU seconds per variant, and each
regime's wall time against idle) and the load average, for docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from kalm_runtime.processes import stop_process

STAGES = ("train", "sample", "detect", "render")
CELL_STAGES = ("detect", "render")  # need --cell-skill
KNOBS = {"train": "KALM_TORCH_THREADS", "sample": "KALM_TORCH_THREADS", "detect": "KALM_PERCEPTION_THREADS",
         "render": "LP_NUM_THREADS"}  # the variable each stage's thread variant sets
VIEWS, RENDERS = 6, 30
REGIMES = ("idle", "cell", "hog")


def child(stage: str, folder: Path, steps: int) -> int:
    """One measurement in this process: prints {"wall": s, "cpu": s}."""
    import dataclasses

    from kalm_policy.config import PolicyConfig
    from kalm_runtime.compute import configure_torch

    configure_torch()
    if stage in CELL_STAGES:
        return cell_child(stage, folder)
    demos = pickle.loads((folder / "demos.pkl").read_bytes())
    if stage == "train":
        from kalm_policy.train import train_policy

        config = dataclasses.replace(PolicyConfig(), train_steps=steps)
        started, cpu = time.perf_counter(), time.process_time()
        train_policy(demos, config, seed=0, progress=False)
    else:
        from kalm_policy.registry import load_policy

        policy = load_policy(folder / "policy.pt")
        keypoints = pickle.loads((folder / "keypoints.pkl").read_bytes())
        policy.sample(keypoints, count=16, seed=0)  # warm-up
        started, cpu = time.perf_counter(), time.process_time()
        for call in range(10):
            policy.sample(keypoints, count=16, seed=call)
    print(json.dumps({"wall": time.perf_counter() - started, "cpu": time.process_time() - cpu}))
    return 0


def cell_child(stage: str, folder: Path) -> int:
    """Detection on the prepared views, or rendering of the cell: prints {"wall": s, "cpu": s}."""
    from kalm_cell.sim.cell import SimCell

    skill, task = json.loads((folder / "cell.json").read_text()).values()
    if stage == "render":
        cell = SimCell(task)
        cell.reset(5000)
        cell.render()  # warm-up: the renderer's context
        started, cpu = time.perf_counter(), time.process_time()
        for _ in range(RENDERS):
            cell.render()
    else:
        from kalm_perception.detect import KeypointDetector

        frames = pickle.loads((folder / "frames.pkl").read_bytes())
        detector = KeypointDetector(Path(skill))
        detector.detect(frames[0])  # warm-up
        started, cpu = time.perf_counter(), time.process_time()
        for frame in frames:
            detector.detect(frame)
    print(json.dumps({"wall": time.perf_counter() - started, "cpu": time.process_time() - cpu}))
    return 0


def prepare_cell(folder: Path, skill: Path) -> None:
    """VIEWS rendered views of the skill's task for the detection child, and the skill and task for both."""
    import numpy as np

    from kalm_cell.run_cli import skill_identity
    from kalm_cell.sim.cell import SimCell
    from kalm_perception.geometry import RGBDFrame

    _, task = skill_identity(skill, None)
    cell, frames = SimCell(task), []
    for seed in range(5000, 5000 + VIEWS):
        cell.reset(seed)
        rendered = cell.render()
        k = rendered.intrinsics
        K = np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])
        frames.append(RGBDFrame(rendered.rgb, rendered.depth, K, rendered.extrinsics, name=f"seed {seed}"))
    (folder / "frames.pkl").write_bytes(pickle.dumps(frames))
    (folder / "cell.json").write_text(json.dumps({"skill": str(skill.resolve()), "task": task}))


def prepare(folder: Path) -> None:
    """Demos, a briefly trained policy and a keypoint set for the children."""
    import dataclasses

    from kalm_cell.metaworld_benchmark import collect_demos
    from kalm_envs.metaworld.world import MetaWorldWorld
    from kalm_policy.base import write_checkpoint
    from kalm_policy.config import PolicyConfig
    from kalm_policy.train import train_policy
    from kalm_runtime.compute import configure_torch

    os.environ["KALM_TORCH_THREADS"] = "1"  # set-up only; the measured children set their own
    configure_torch()
    world = MetaWorldWorld("drawer-open", render=False)
    demos, _ = collect_demos(world, 0, 10)
    world.reset(12345)
    (folder / "keypoints.pkl").write_bytes(pickle.dumps(world.keypoints()))
    world.close()
    (folder / "demos.pkl").write_bytes(pickle.dumps(demos))
    result = train_policy(demos, dataclasses.replace(PolicyConfig(), train_steps=50), seed=0, progress=False)
    write_checkpoint(folder / "policy.pt", result.policy)


def variant_env(stage: str, variant: str) -> dict[str, str]:
    """A variant of `stage`'s knob: a thread count, `p` appended for OpenMP's passive wait policy (`2p`)."""
    env = dict(os.environ, **{KNOBS[stage]: variant.rstrip("p")})
    if variant.endswith("p"):
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    return env


def stage_variants(stage: str, variants: list[str]) -> list[str]:
    """The variants that mean something for `stage` (OpenMP's wait policy is torch's)."""
    return variants if KNOBS[stage] == "KALM_TORCH_THREADS" else list(dict.fromkeys(v.rstrip("p") for v in variants))


def measure(stage: str, threads: str, folder: Path, steps: int) -> dict[str, float]:
    env = variant_env(stage, threads)
    done = subprocess.run([sys.executable, "-m", "benchmarks.thread_ab", "--child", stage, str(folder),
                           "--steps", str(steps)], env=env, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"{stage} with {threads} threads failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def hog(cores: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(cores)]


CELL_DOMAIN = 93  # the cell regime's graph: no other process of this benchmark is in it
CELL_START = 30.0  # s for the graph's start-up (imports, model build, skill loading) before measuring


def sim_cell(skill: Path) -> list[subprocess.Popen]:
    """The sim cell graph at a 30 Hz camera, started and given CELL_START s to come up."""
    from kalm_cell.run_cli import skill_identity

    _, task = skill_identity(skill, None)
    cell = subprocess.Popen([sys.executable, "-m", "kalm_cell.cli", "launch", "kalm_bringup", "sim_cell.launch.yaml",
                             f"skill_dir:={skill.resolve()}", f"task:={task}", "real_time:=true", "camera_rate:=30.0"],
                            env=dict(os.environ, ROS_DOMAIN_ID=str(CELL_DOMAIN)), stdout=subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)
    time.sleep(CELL_START)
    if cell.poll() is not None:
        raise RuntimeError(f"the sim cell graph exited {cell.returncode} during start-up")
    return [cell]


def background(regime: str, cell_skill: Path | None) -> list[subprocess.Popen]:
    """The load of `regime`: nothing, one busy process per core, or the sim cell graph."""
    if regime == "hog":
        return hog(os.cpu_count() or 2)
    return sim_cell(cell_skill) if regime == "cell" else []


def run_regime(regime: str, variants: list[str], rounds: int, folder: Path, steps: int,
               cell_skill: Path | None = None, stages: tuple[str, ...] = STAGES) -> dict:
    hogs = background(regime, cell_skill)
    figures: dict = {(stage, v): [] for stage in stages for v in stage_variants(stage, variants)}
    loads = [os.getloadavg()[0]]
    try:
        for round_index in range(rounds):
            for stage in stages:
                ordered = stage_variants(stage, variants)
                for threads in ordered if round_index % 2 == 0 else ordered[::-1]:
                    figures[(stage, threads)].append(measure(stage, threads, folder, steps))
                    print(f"  {regime} round {round_index + 1}/{rounds} {stage} threads={threads}: "
                          f"{figures[(stage, threads)][-1]['wall']:.1f} s", flush=True)
            loads.append(os.getloadavg()[0])
    finally:
        for process in hogs:
            stop_process(process)
    return {"figures": figures, "loads": loads}


def report(results: dict, variants: list[str], steps: int, stages: tuple[str, ...] = STAGES) -> None:
    names = {"train": f"train {steps} steps", "sample": "sample 16 x 10 calls",
             "detect": f"detect {VIEWS} views", "render": f"render {RENDERS} frames"}
    print("\n| stage | regime | threads (variable) | wall s (median) | CPU s (median) | wall vs idle | load |")
    print("|---|---|---|---|---|---|---|")
    for stage in stages:
        for regime, result in results.items():
            for threads in stage_variants(stage, variants):
                runs = result["figures"][(stage, threads)]
                wall = statistics.median(r["wall"] for r in runs)
                cpu = statistics.median(r["cpu"] for r in runs)
                idle = results.get("idle")
                ratio = ""
                if idle is not None:
                    base = statistics.median(r["wall"] for r in idle["figures"][(stage, threads)])
                    ratio = f"{wall / base:.2f}x"
                print(f"| {names[stage]} | {regime} | {threads} ({KNOBS[stage]}) | {wall:.2f} | {cpu:.2f} | {ratio} | "
                      f"{min(result['loads']):.1f}-{max(result['loads']):.1f} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--regimes", default="idle,hog", help="idle, cell (needs --cell-skill), hog")
    parser.add_argument("--cell-skill", type=Path, help="trained sim-cell skill: the cell regime's graph loads it, "
                        "and detection and rendering are measured on its task")
    parser.add_argument("--threads", default="1,2,2p", help="variants: thread counts, `p` = OMP_WAIT_POLICY=PASSIVE")
    parser.add_argument("--child", nargs=2, metavar=("STAGE", "FOLDER"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        return child(args.child[0], Path(args.child[1]), args.steps)
    variants, regimes = args.threads.split(","), args.regimes.split(",")
    if unknown := [r for r in regimes if r not in REGIMES]:
        parser.error(f"--regimes: unknown {', '.join(unknown)} (choose from {', '.join(REGIMES)})")
    if "cell" in regimes and args.cell_skill is None:
        parser.error("--regimes cell needs --cell-skill SKILL (a trained skill, e.g. make demo's)")
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        print("preparing demos and a policy ...", flush=True)
        prepare(folder)
        stages = STAGES if args.cell_skill else tuple(s for s in STAGES if s not in CELL_STAGES)
        if args.cell_skill:
            prepare_cell(folder, args.cell_skill)
        results = {regime: run_regime(regime, variants, args.rounds, folder, args.steps, args.cell_skill, stages)
                   for regime in regimes}
    report(results, variants, args.steps, stages)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
