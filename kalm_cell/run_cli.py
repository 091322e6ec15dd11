"""`kalm run SKILL_DIR`: run a trained skill through /kalm/run_skill, in the sim cell by default.

Unless a sim cell already runs in its namespace it starts `sim_cell.launch.yaml` itself (stopped at the end); it
resets the simulator to a new seed before every trial, judges success by the simulator's task check, and writes
results.json, table.md and report.md (trajectory plot, per-stage timings, keypoint overlays) to --out, rewritten
after every trial.

It never starts a second graph on the names of a running one (two executives would share /kalm/run_skill, two
simulators /kalm/sim/reset). A sim cell already running in the namespace with the same skill_dir is used, as with
--no-launch, and said so in one line; one with another skill, or only some of the cell's servers (a robot cell, a
stray node), is refused with the command to use instead. --no-launch waits for a cell started elsewhere.

A node of the cell that dies (or, with --launch, the launched graph stopping) ends the run within seconds with an
error naming the node, and with --launch the cause from its lines in graph.log; the trials that finished stay in
the report.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import subprocess
import sys
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

from tqdm import tqdm

from kalm_cell.sim.tasks import task_names
from kalm_runtime.errors import CliError

# Hz of the simulated scene camera during trials. A trial needs one frame per decision; at the bridge's 30 Hz the
# software renderer takes about half a core from the nodes that are deciding, which a real camera does not.
TRIAL_CAMERA_RATE = 10.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("skill_dir", type=Path, help="skill directory (kalm distill + kalm train)")
    parser.add_argument("--trials", type=int, default=1, help="trials, each on a new random scene (default 1)")
    parser.add_argument("--task", choices=task_names(), help="sim task (default: from the skill directory's name)")
    parser.add_argument("--first-seed", type=int, default=1000, help="scene seed of the first trial (default 1000; "
                        "demos are recorded from seed 0)")
    parser.add_argument("--dry-run", action="store_true", help="plan every trial, move nothing")
    parser.add_argument("--no-launch", action="store_true",
                        help="never launch: wait for a cell graph started elsewhere (a running one is found and "
                             "used without this flag too)")
    parser.add_argument("--namespace", default="", help="the cell's namespace (a launch's namespace:=; default none)")
    parser.add_argument("--out", type=Path, help="report folder (default runs/<timestamp>-<task>)")
    parser.add_argument("--camera-distance", type=float, nargs=2, default=(1.5, 2.0), metavar=("MIN", "MAX"),
                        help="scene camera distance range in m (default 1.5 2.0, the paper's)")
    add_perturb_arguments(parser, "nudge the object once per trial, by a random 5-10 cm and 10-30 deg (seeded by "
                                  "the trial's seed): during the approach, or as the execution starts (just before "
                                  "contact)")
    parser.add_argument("--closed-loop", action="store_true",
                        help="the launched cell's executive watches the object until the tool touches it (the "
                             "approach, the execution before contact) and re-plans when it moved (watch_object:=true)")
    parser.add_argument("--camera-rate", type=_positive_rate, default=TRIAL_CAMERA_RATE, metavar="HZ",
                        help=f"Hz of the launched sim camera's 640x480 RGBD frames (default {TRIAL_CAMERA_RATE:g}; "
                             "30 is a RealSense's)")


def add_perturb_arguments(parser: argparse.ArgumentParser, perturb_help: str) -> None:
    """--perturb STAGE and --perturb-delay S (`perturb_option` reads them)."""
    parser.add_argument("--perturb", choices=("approach", "execute"), help=perturb_help)
    parser.add_argument("--perturb-delay", type=float, default=0.5, metavar="S",
                        help="s after that stage starts (default 0.5)")


def _positive_rate(text: str) -> float:
    rate = float(text)
    if not rate > 0:
        raise argparse.ArgumentTypeError(f"{text}: a camera rate must be > 0 Hz")
    return rate


def skill_identity(skill_dir: Path, task: str | None) -> tuple[str, str]:
    """(skill name as the nodes know it, sim task) of a trained skill directory."""
    metadata_file = skill_dir / "skill.json"
    if not skill_dir.is_dir():
        demo_skill = _latest_demo_skill(skill_dir.name)
        hint = (f": did you mean {demo_skill} (the skill `make demo` trained)?" if demo_skill is not None else
                f": distil one with `kalm distill --task TEXT --demos BAGS --out {skill_dir}`, then "
                f"`kalm train {skill_dir}`")
        raise CliError(f"{skill_dir}: no such skill directory{hint}")
    if not metadata_file.is_file():
        raise CliError(f"{skill_dir}: not a skill directory (no skill.json): run `kalm distill` first, "
                       f"with `--out {skill_dir}`")
    if not (skill_dir / "policy" / "checkpoint.pt").is_file():
        raise CliError(f"{skill_dir}: no policy/checkpoint.pt: run `kalm train {skill_dir}` first")
    from kalm_policy.base import keypoint_set_problem  # a checkpoint trained for other keypoints (re-distilled)

    if problem := keypoint_set_problem(skill_dir):
        raise CliError(problem)
    name = json.loads(metadata_file.read_text()).get("name") or skill_dir.resolve().name
    task = task or task_in_name(skill_dir.resolve().name)
    if task is None:
        raise CliError(f"cannot tell the sim task from '{skill_dir.name}': give --task ({', '.join(task_names())})")
    return name, task


def _latest_demo_skill(name: str, runs: Path = Path("runs")) -> Path | None:
    """The newest runs/<timestamp>-demo/skills/NAME (where `make demo` writes its skill), None when there is none."""
    found = sorted(runs.glob(f"*-demo/skills/{name}")) if name else []
    return next((path for path in reversed(found) if (path / "skill.json").is_file()), None)


def task_in_name(name: str) -> str | None:
    """The first registered task whose name `name` contains, skipping one that another match contains
    (a directory `drawer-open-far` is that task, not drawer-open)."""
    found = [task for task in task_names() if task in name]
    return next((task for task in found if not any(task != other and task in other for other in found)), None)


@contextmanager
def sim_graph(skill_dir: Path, task: str, log_path: Path, first_seed: int,
              camera_distance: tuple[float, float] = (1.5, 2.0), namespace: str = "",
              camera_rate: float = TRIAL_CAMERA_RATE, closed_loop: bool = False):
    """The sim cell graph as a `kalm launch` child process, stopped with SIGINT on exit.

    The simulator runs in real time, as the arm would, with the camera at `camera_rate` (TRIAL_CAMERA_RATE by
    default): run as fast as possible, it renders without pause and takes a core from the nodes that are deciding.
    """
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "w") as log:
        process = subprocess.Popen([sys.executable, "-m", "kalm_cell.cli", "launch", "kalm_bringup",
                                    "sim_cell.launch.yaml", f"skill_dir:={skill_dir.resolve()}", f"task:={task}",
                                    f"seed:={first_seed}", "real_time:=true", f"camera_rate:={camera_rate}",
                                    f"camera_distance:=[{camera_distance[0]}, {camera_distance[1]}]",
                                    f"namespace:={namespace}", f"watch_object:={str(closed_loop).lower()}"],
                                   stdout=log, stderr=subprocess.STDOUT)
        try:
            yield process
        finally:
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
                try:
                    process.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    process.kill()


def run_trials(skill_dir: Path, task: str, skill: str, trials: int, first_seed: int, dry_run: bool,
               out: Path, launch: bool = True, camera_distance: tuple[float, float] = (1.5, 2.0),
               namespace: str = "", camera_rate: float = TRIAL_CAMERA_RATE, perturb=None,
               closed_loop: bool = False) -> Path:
    from kalm_cell.cell_client import CellClient, NodeGone, marker_views
    from kalm_cell.report import write_run_report

    graph_log = out / "graph.log"
    records = []
    views, executed = None, None

    def save(error: str | None = None) -> Path:
        return write_run_report(out, task, skill_dir, records, views, executed, {"error": error} if error else None)

    with CellClient(namespace=namespace) as cell, ExitStack() as stack:
        if launch and running_cell_to_use(cell, skill_dir, namespace):
            launch = False
        process = stack.enter_context(sim_graph(skill_dir, task, graph_log, first_seed, camera_distance, namespace,
                                                camera_rate, closed_loop)
                                      if launch else _nothing())
        start = f"`kalm launch kalm_bringup sim_cell.launch.yaml skill_dir:={skill_dir}" + \
            (f" namespace:={namespace}`" if namespace else "`")
        print(f"waiting for the cell graph {f'(log: {graph_log})' if launch else f'(start it with {start})'} ...",
              flush=True)
        launched = LaunchWatch(graph_log, process) if launch else None
        try:
            _wait_graph(cell, launched, graph_log if launch else start)
            _wait_for_first_frame(cell, task, skill, first_seed, also=launched)
            bar = tqdm(range(trials), desc=f"{task} trials", unit="trial")
            for index in bar:
                seed = first_seed + index
                cell.reset(task, seed, also=launched)
                record = cell.run_trial(skill, seed, dry_run=dry_run, also=launched, perturb=perturb)
                records.append(record)
                if views is None and marker_views(cell.markers)["candidates"]:  # the first trial that sampled
                    import numpy as np

                    views, executed = marker_views(cell.markers), np.array(cell.tool_path).reshape(-1, 3)
                bar.set_postfix(success=f"{sum(r.success for r in records)}/{len(records)}")
                if not record.success:  # a stage failed, or the task was not achieved (the reason says by how much)
                    tqdm.write(f"seed {seed}: {record.reason}")
                report = save()
        except NodeGone as fault:
            message = str(fault) if launched is None else launched.explain(fault)
            kept = f"; the {len(records)} finished trial(s) are in {save(message)}" if records else ""
            raise CliError(f"the cell lost a node: {message}{kept}") from None
    if not records:
        report = save()
    print(f"{sum(r.success for r in records)}/{len(records)} successful; report: {report}")
    return report


def running_cell_to_use(cell, skill_dir: Path, namespace: str = "") -> bool:
    """Whether a sim cell for `skill_dir` already runs in the client's namespace (then `kalm run` uses it, saying
    so in one line); False when none of the cell's names is served; a CliError, with the command to use instead,
    when a cell with another skill, or only part of one, holds them (a launch would start a second graph)."""
    from kalm_cell.cell_client import CELL_NAMES
    from kalm_runtime import graph_names

    found = cell.running_cell()
    if not found:
        return False
    ns = f" --namespace {namespace}" if namespace else ""
    ns_arg = f" namespace:={namespace}" if namespace else ""
    served = ", ".join(f"{server.name} ({server.node})" for server in found.values())
    missing = [cell.name(name) for name, _ in CELL_NAMES if name not in found]
    stop = "stop it (Ctrl-C in the shell that launched it, or end those nodes)"
    if graph_names.RUN_SKILL not in found or graph_names.SIM_RESET not in found:
        raise CliError(f"part of a cell is already running on these names ({served}; not served: "
                       f"{', '.join(missing)}): `kalm run` would start a second graph beside it. {stop.capitalize()} "
                       f"and run again, or launch a whole sim cell (`kalm launch kalm_bringup sim_cell.launch.yaml "
                       f"skill_dir:={skill_dir}{ns_arg}`) and use it with `kalm run {skill_dir} --no-launch{ns}`")
    executive = found[graph_names.RUN_SKILL].node
    perception = found.get(graph_names.DETECT_KEYPOINTS)
    running = cell.parameter(perception.node, "skill_dir") if perception is not None else None
    if running is not None and not _same_dir(str(running), skill_dir):
        again = f"run `kalm run {skill_dir}{ns}` again"
        if running:
            fix = f"Run that skill on it with `kalm run {running} --no-launch{ns}`, or {stop} and {again}"
        else:
            fix = f"{stop.capitalize()} and {again}"
        loaded = f"skill_dir:={running}" if running else "no skill loaded (its skill_dir is empty)"
        raise CliError(f"a cell graph is already running on these names with {loaded} ({perception.node}): "
                       f"`kalm run` does not start a second graph beside it. {fix}")
    unchecked = "" if running is not None else " (its skill_dir could not be read: it must have loaded this skill)"
    print(f"a cell graph is already running ({cell.name(graph_names.RUN_SKILL)} served by {executive}): using it, "
          f"as with --no-launch; it keeps running afterwards{unchecked}", flush=True)
    return True


def _same_dir(running: str, skill_dir: Path) -> bool:
    """Whether the running graph's skill_dir (relative ones as seen from here) is `skill_dir`."""
    return bool(running) and Path(running).expanduser().resolve() == skill_dir.expanduser().resolve()


class LaunchWatch:
    """The launched graph as `kalm launch` reports it in graph.log: a node that exits is a `NodeGone` naming it
    and its last error line (the launcher logs "<node> exited with code N" within 50 ms of the exit)."""

    EXITED = re.compile(r"^\[kalm launch\] (\S+) exited with code (-?\d+)", re.MULTILINE)
    ERROR = re.compile(r"([\w.]*(Error|Exception)\b.*|.*\berror\b.*)", re.IGNORECASE)

    def __init__(self, log: Path, process: subprocess.Popen | None) -> None:
        self.log, self.process = log, process

    def __call__(self):
        from kalm_cell.cell_client import NodeGone

        text = self.log.read_text(errors="replace") if self.log.is_file() else ""
        exited = self.EXITED.search(text)
        if exited is not None:
            return NodeGone(self._describe(text, exited.group(1), int(exited.group(2))), node=exited.group(1))
        if self.process is not None and self.process.poll() is not None:
            return NodeGone(f"kalm launch exited with code {self.process.returncode} (see {self.log})")
        return None

    def explain(self, fault) -> str:
        """`fault` with the cause from graph.log when the node it names logged one."""
        name = fault.node.rsplit("/", 1)[-1]
        if not name or str(fault).startswith(name):
            return str(fault)
        cause = self.cause(self.log.read_text(errors="replace") if self.log.is_file() else "", name)
        return f"{fault}{f' ({name} logged: {cause})' if cause else ''}"

    def cause(self, text: str, name: str, or_last: bool = False) -> str:
        """The last error-like line node `name` printed (its lines are `[name   ] ...`), else its last line if
        `or_last`, else ""."""
        lines = [line.strip() for line in re.findall(rf"^\[{re.escape(name)}\s*\] (.*)$", text, re.MULTILINE)]
        errors = [line for line in lines if self.ERROR.fullmatch(line)]
        return errors[-1] if errors else lines[-1] if or_last and lines else ""

    def _describe(self, text: str, name: str, code: int) -> str:
        cause = self.cause(text, name, or_last=True)
        return f"{name} exited with code {code}{f': {cause}' if cause else ''} (see {self.log})"


@contextmanager
def _nothing():
    yield None


def _wait_graph(cell, launched: LaunchWatch | None, graph_log: Path | str, timeout: float = 180.0) -> None:
    """Until the cell answers; `graph_log` is the launched graph's log, or (--no-launch) the command that starts
    one, for the message when none comes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        fault = launched() if launched is not None else None
        if fault is not None:
            tail = graph_log.read_text(errors="replace").splitlines()[-15:]
            raise CliError(f"the cell graph stopped during start-up: {fault}\n  " + "\n  ".join(tail))
        try:
            cell.wait_for_graph(timeout=2.0)
            return
        except CliError:
            continue
    if launched is None:
        raise CliError(f"no cell graph answered within {timeout:.0f} s: start one with {graph_log}")
    raise CliError(f"the cell graph did not come up within {timeout:.0f} s (see {graph_log})")


def _wait_for_first_frame(cell, task: str, skill: str, seed: int, timeout: float = 60.0, also=None) -> None:
    """Right after launch the perception node may not have its first RGBD frame: dry-run until it has."""
    deadline = time.monotonic() + timeout
    cell.reset(task, seed, also=also)
    while time.monotonic() < deadline:
        record = cell.run_trial(skill, seed, dry_run=True, also=also)
        if "received yet" not in record.reason:
            return
        time.sleep(1.0)
    raise CliError(f"the perception node received no RGBD frame within {timeout:.0f} s")


def run(args: argparse.Namespace) -> int:
    skill, task = skill_identity(args.skill_dir, args.task)
    out = args.out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{task}"
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out}: exists and is not a directory")
    run_trials(args.skill_dir, task, skill, args.trials, args.first_seed, args.dry_run, out,
               launch=not args.no_launch, camera_distance=tuple(args.camera_distance), namespace=args.namespace,
               camera_rate=args.camera_rate, perturb=perturb_option(args), closed_loop=args.closed_loop)
    return 0


def perturb_option(args: argparse.Namespace):
    """The Perturb of `add_perturb_arguments`' options, None without --perturb; a CliError for a negative delay."""
    from kalm_cell.cell_client import Perturb

    if args.perturb is None:
        return None
    if not args.perturb_delay >= 0:
        raise CliError(f"--perturb-delay {args.perturb_delay}: must be >= 0 s")
    return Perturb(args.perturb, args.perturb_delay)
