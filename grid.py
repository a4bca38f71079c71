"""Grids: which of a grid's runs are done already, and the rest as worker processes or Ray tasks.

run.py plans a grid from the command line (every strategy x seed, each run's flags checked). Here
each planned run is matched with an earlier run folder of the same experiment, skipped when it is
complete and resumed when it was interrupted; the commands that remain run `workers` at a time, or
as tasks on a Ray cluster.
"""

import os
import signal
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor


from training import next_action, read_config, run_state, single_run_config, unread


def pending(planned):
    """planned: [(Namespace, argv)] of the grid's runs -> the argv of each run still to do: a new
    run's own, or --resume for an earlier folder of the same experiment (training.next_action decides
    for the grid as for --resume). Complete runs are skipped, and said so. ValueError, before
    anything runs, for a folder that cannot reach the grid's budget."""
    jobs = []
    for job_args, job in planned:
        existing = find_run(job_args)
        action = next_action(existing, job_args.steps) if existing else "new"
        if action == "done":
            print(f"skip {existing}: complete ({run_state(existing)[1]} steps)", file=sys.stderr)
            continue
        # a run stopped before its first checkpoint is started over in its folder: nothing to keep
        jobs.append(job if action == "new" else resume_job(existing, job_args) + ["--restart"] * (action == "restart"))
    return jobs


def resume_job(existing, args):
    """The argv that continues the run in folder existing with the grid's budget and its launch
    flags (--stop-at, --checkpoint-minutes, --no-progress): the run's settings come from its folder."""
    job = ["--resume", existing, "--steps", str(args.steps), "--checkpoint-minutes", str(args.checkpoint_minutes)]
    if args.stop_at is not None:
        job += ["--stop-at", str(args.stop_at)]
    return job + ([] if args.progress else ["--no-progress"])


def find_run(args):
    """An earlier run folder of this exact experiment (any budget), or None."""
    config = single_run_config(args)
    prefix = f"{args.env}__{args.replay}__{args.seed}__"
    if not os.path.isdir(args.runs_dir):
        return None
    for name in sorted(os.listdir(args.runs_dir)):
        path = os.path.join(args.runs_dir, name, "config.json")
        if name.startswith(prefix) and os.path.isfile(path):
            try:
                saved = read_config(path)
            except (OSError, ValueError):
                print(f"warning: {path} cannot be read; that folder is not reused", file=sys.stderr)
                continue
            saved["env_option"] = [list(o) for o in saved["env_option"]]
            if same_experiment(saved, config):
                return os.path.join(args.runs_dir, name)
    return None


def same_experiment(a, b):
    """Two configs describe the same experiment: the budget may grow, the folder may have moved, the
    code may be another commit's, its values may come from a --preset or from their flags, and
    settings that the run does not read (a uniform run's refresh, say) may differ."""
    differ_freely = {"steps", "runs_dir", "commit", "dirty", "preset", "preset_set"} | unread(a) | unread(b)
    return {k: v for k, v in a.items() if k not in differ_freely} == {k: v for k, v in b.items() if k not in differ_freely}


def run_processes(commands, workers):
    """Each command as a child process, `workers` at a time; returns their exit codes and whether a
    Ctrl-C or SIGTERM stopped the grid. A stop is passed on to the running children as SIGTERM
    (each checkpoints and exits), and no further command starts."""
    live, lock, stop = set(), threading.Lock(), threading.Event()

    def one(command):
        with lock:
            if stop.is_set():
                return None
            child = subprocess.Popen(command)
            live.add(child)
        code = child.wait()
        with lock:
            live.discard(child)
        return code

    def request_stop(signum, frame):
        stop.set()
        with lock:
            for child in live:
                child.terminate()
    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with ThreadPoolExecutor(workers) as pool:
            codes = list(pool.map(one, commands))
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    return codes, stop.is_set()


def run_on_ray(commands, address, threads):
    """Each command as a Ray task holding `threads` CPUs; returns their exit codes. On a cluster
    of several machines, the project and --runs-dir must sit at the same path on every node."""
    try:
        import ray
    except ImportError:
        raise SystemExit('--ray needs Ray: pip install ".[ray]"')
    ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=threads)(lambda command: subprocess.run(command).returncode)
        return ray.get([task.remote(c) for c in commands])
    finally:
        ray.shutdown()

