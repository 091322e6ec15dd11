"""Where a trial's decision time goes, with the whole sim cell running: per-stage times and sampled stacks.

    python -m benchmarks.decision_profile SKILL_DIR [--trials 20] [--out OUT] [--rate 100] [--top 10] [KALM RUN ARGS]

Runs `kalm run SKILL_DIR --trials N` (which launches the sim cell graph: bridge publishing 30 Hz RGBD, perception,
policy, planner, executive) and watches each node process as it appears: its threads' CPU time from /proc (what
each thread really used, native work such as rendering, torch and Open3D included) and py-spy samples of the
thread holding Python's lock (`py-spy record --gil --format raw`: where the Python time goes; without --gil py-spy
also counts threads waiting for the lock, and an idle bridge's executor thread read 34% busy against 4% measured).
All of it from the trials' start on (not the nodes' start-up). Other arguments go to `kalm run` (--task,
--first-seed, ...). Writes into OUT: the run's report (run/), one collapsed-stack file per node (<node>.txt: the
input of any flame-graph tool) and profile.md: the per-stage medians and 90th percentiles of the trials, each
node's CPU seconds by thread, and the functions holding most of its Python samples, by self time and by inclusive
time of our own code. py-spy reads other processes' memory: run as root (or with ptrace allowed). On shared cores,
compare figures taken at the same load (printed beside them).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

NODE_ARGUMENT = re.compile(r"__node:=(\S+)")
OUR_CODE = re.compile(r"\((?:.*/)?(kalm_\w+|benchmarks)/")  # a frame of ours: "function (path/kalm_x/file.py:12)"
STAGES = ("detect", "sample", "feasibility", "motion")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("skill_dir", type=Path)
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("runs") / time.strftime("%Y%m%d-%H%M%S-profile"))
    parser.add_argument("--rate", type=int, default=100, help="py-spy samples per second (default 100)")
    parser.add_argument("--top", type=int, default=10, help="functions listed per node (default 10)")
    args, run_arguments = parser.parse_known_args(argv)
    py_spy = Path(sys.executable).with_name("py-spy")
    if not py_spy.is_file():
        parser.error(f"{py_spy} is missing: `make setup` installs py-spy from requirements/lock.txt")
    args.out.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    run = subprocess.Popen([sys.executable, "-m", "kalm_cell.cli", "run", str(args.skill_dir), "--trials",
                            str(args.trials), "--out", str(args.out / "run"), *run_arguments],
                           stderr=subprocess.PIPE)
    trials_started = threading.Event()
    threading.Thread(target=_forward, args=(run.stderr, trials_started), daemon=True).start()
    trials_started.wait()  # from here on: the trials, not the nodes' start-up (imports, loading the skill)
    profilers, threads = attach_while_running(run, py_spy, args.out, args.rate)
    for profiler in profilers.values():  # they end with their node; a stuck one is told to write and stop
        try:
            profiler.wait(timeout=30)
        except subprocess.TimeoutExpired:
            profiler.send_signal(signal.SIGINT)
            profiler.wait(timeout=30)
    results = args.out / "run" / "results.json"
    if run.returncode != 0 or not results.is_file():
        print(f"decision_profile: `kalm run` failed (exit {run.returncode}); see {args.out / 'run'}", file=sys.stderr)
        return 1
    trials = json.loads(results.read_text())["trials"]
    text = profile_markdown(trials, {node: args.out / f"{node}.txt" for node in profilers}, threads, args.rate,
                            args.top, (load, os.getloadavg()[0]))
    (args.out / "profile.md").write_text(text)
    print(text)
    return 0


def _forward(stream, trials_started: threading.Event) -> None:
    """Copy `kalm run`'s stderr through as it comes (a progress bar redraws without newlines); set
    `trials_started` at its trial progress bar (or when it ends)."""
    seen = b""
    while chunk := os.read(stream.fileno(), 4096):
        sys.stderr.buffer.write(chunk)
        sys.stderr.flush()
        seen = (seen + chunk)[-64:]
        if b" trials:" in seen:
            trials_started.set()
    trials_started.set()


def attach_while_running(run: subprocess.Popen, py_spy: Path, out: Path,
                         rate: int) -> tuple[dict[str, subprocess.Popen], dict[str, Counter]]:
    """A py-spy recorder on each node process of `run`'s graph, attached as the node appears, and each node's CPU
    seconds by thread name from then on (each thread's last reading, 0.5 s at most before it ended), until `run`
    ends."""
    profilers: dict[str, subprocess.Popen] = {}
    readings: dict[str, dict[int, tuple[str, float]]] = {}
    before = {node: thread_cpu(pid) for node, pid in node_processes(run.pid).items()}  # start-up, left out
    while run.poll() is None:
        for node, pid in node_processes(run.pid).items():
            if node not in profilers:
                profilers[node] = subprocess.Popen(
                    [str(py_spy), "record", "--gil", "--format", "raw", "--rate", str(rate), "--pid", str(pid),
                     "--nonblocking", "--output", str(out / f"{node}.txt")],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            readings.setdefault(node, {}).update(thread_cpu(pid))  # threads that ended keep their last reading
        time.sleep(0.5)
    threads = {node: Counter() for node in readings}
    for node, by_thread in readings.items():
        for thread, (name, seconds) in by_thread.items():
            threads[node][name] += seconds - before.get(node, {}).get(thread, (name, 0.0))[1]
    return profilers, threads


def thread_cpu(pid: int) -> dict[int, tuple[str, float]]:
    """{thread id: (name, CPU seconds, user + system)} of a process's threads now."""
    threads: dict[int, tuple[str, float]] = {}
    tick = os.sysconf("SC_CLK_TCK")
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return threads
    for task in tasks:
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            threads[int(task.name)] = ((task / "comm").read_text().strip(), (int(fields[11]) + int(fields[12])) / tick)
        except OSError:
            continue
    return threads


def node_processes(ancestor: int) -> dict[str, int]:
    """{node name: pid} of the processes below `ancestor` whose command line names a ROS node (`__node:=`)."""
    parents, nodes = {}, {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # the process has gone
            continue
        parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
        if match := NODE_ARGUMENT.search(command):
            nodes[int(entry.name)] = match[1]
    return {name: pid for pid, name in nodes.items() if _descends(pid, ancestor, parents)}


def _descends(pid: int, ancestor: int, parents: dict[int, int]) -> bool:
    while pid in parents and pid != ancestor:
        pid = parents[pid]
    return pid == ancestor


def read_stacks(path: Path) -> Counter:
    """py-spy's raw (collapsed) format: one "frame;frame;...;leaf COUNT" line per distinct stack."""
    stacks: Counter = Counter()
    if path.is_file():
        for line in path.read_text().splitlines():
            stack, _, count = line.rpartition(" ")
            if stack and count.isdigit():
                stacks[stack] += int(count)
    return stacks


def hot_functions(stacks: Counter, top: int) -> tuple[list[tuple[str, int]], list[tuple[str, int]]]:
    """(by self samples: the leaf frame; by inclusive samples: frames of our own code anywhere on the stack)."""
    own, inclusive = Counter(), Counter()
    for stack, count in stacks.items():
        frames = stack.split(";")
        own[_function(frames[-1])] += count
        for frame in {_function(f) for f in frames if OUR_CODE.search(f)}:
            inclusive[frame] += count
    return own.most_common(top), inclusive.most_common(top)


def _function(frame: str) -> str:
    """"name (path/to/file.py:12)" -> "name (file.py)": one entry per function, not per line."""
    name, _, where = frame.partition(" (")
    return f"{name} ({Path(where.rstrip(')').rsplit(':', 1)[0]).name})" if where else name


def stage_table(trials: list[dict]) -> list[str]:
    rows = ["| stage | median s | p90 s | trials |", "|---|---|---|---|"]
    columns = [[t["stage_times"][i] for t in trials if len(t["stage_times"]) > i and t["stage_times"][i] > 0]
               for i in range(len(STAGES))]
    decisions = [sum(t["stage_times"][:3]) for t in trials if len(t["stage_times"]) >= 3 and t["stage_times"][2] > 0]
    for name, values in [*zip(STAGES, columns, strict=True), ("decision (detect + sample + feasibility)", decisions)]:
        if values:
            rows.append(f"| {name} | {np.median(values):.3f} | {np.percentile(values, 90):.3f} | {len(values)} |")
    return rows


def profile_markdown(trials: list[dict], stack_files: dict[str, Path], threads: dict[str, Counter], rate: int,
                     top: int, load: tuple[float, float]) -> str:
    successes = sum(t["success"] for t in trials)
    lines = [f"# Decision profile: {successes}/{len(trials)} trials successful, load average {load[0]:.1f} at the "
             f"start, {load[1]:.1f} at the end", "", "## Stages (as the executive measures them)", "",
             *stage_table(trials), "", "## CPU by node", "", "| node | CPU s | busiest threads (CPU s) |",
             "|---|---|---|"]
    for node, seconds in sorted(threads.items(), key=lambda item: -sum(item[1].values())):
        busiest = ", ".join(f"{name} {value:.1f}" for name, value in seconds.most_common(4))
        lines.append(f"| {node} | {sum(seconds.values()):.1f} | {busiest} |")
    lines += ["", f"## Python time by node (py-spy --gil, {rate} samples/s)", ""]
    for node, path in sorted(stack_files.items()):
        stacks = read_stacks(path)
        total = sum(stacks.values())
        own, inclusive = hot_functions(stacks, top)
        if not total:
            continue
        lines += [f"### {node}: {total / rate:.1f} s holding the lock", "",
                  "| self | share | | ours, inclusive | share |", "|---|---|---|---|---|"]
        for index in range(max(len(own), len(inclusive))):
            left = f"{own[index][0]} | {100 * own[index][1] / total:.0f}%" if index < len(own) else " | "
            right = f"{inclusive[index][0]} | {100 * inclusive[index][1] / total:.0f}%" \
                if index < len(inclusive) else " | "
            lines.append(f"| {left} | | {right} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
