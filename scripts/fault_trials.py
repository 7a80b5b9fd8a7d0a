"""Fault trials: signals to one rank or to mpirun at random moments of a run, and what they leave.

Each trial starts ``mpirun -n RANKS sphpoisson run`` on one output directory that already holds
a complete result, waits a random time (uniform over the length of an undisturbed run, so every
stage is hit), sends SIGINT, SIGTERM or SIGKILL to rank 0, to rank 1 or to mpirun, and checks:

* the job ends (every process of it) within ``--deadline`` seconds of the signal;
* the exit status: 128 + signal for SIGINT/SIGTERM to a rank (Open MPI's mpirun answers its own
  SIGINT/SIGTERM with 1, which is recorded as such); one ``sphpoisson:`` line on stderr (at most
  one when the run had already published its result and was ending);
* the output directory is the previous complete result or a new complete one (marker, summary,
  PVTU index and every piece it names), never anything else;
* no staging or replaced directory and no lock file is left (after SIGKILL they may be: the
  process had no chance; then the next trial's run must remove them, which is checked);
* nothing else in the parent directory changed (a sentinel file and the listing).

A run that finished before the signal counts as such (exit 0, new result).  Prints one line per
trial and a summary; ``--json FILE`` writes every trial.
"""

import argparse
import contextlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIGNALS = {"INT": signal.SIGINT, "TERM": signal.SIGTERM, "KILL": signal.SIGKILL}
SENTINEL = "users-file.txt"


def _env():
    env = dict(os.environ)
    env.pop("SPHPOISSON_DEBUG", None)
    return env


def _command(args, out):
    exe = os.path.join(os.path.dirname(sys.executable), "sphpoisson")
    return ["mpirun", "-n", str(args.ranks), exe, "run", os.path.join(ROOT, "cases", "poisson2d.toml"),
            "--out", out, "--set", f"particles.n=[{args.n},{args.n}]",
            "--set", f'sph.laplacian="{args.laplacian}"', "--quiet"]


def _children(pid):
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return []
    out = []
    for t in tasks:
        try:
            with open(f"/proc/{pid}/task/{t}/children") as fh:
                out += [int(c) for c in fh.read().split()]
        except OSError:
            pass
    return out


def _rank_pid(mpirun_pid, rank):
    for c in _children(mpirun_pid):
        try:
            with open(f"/proc/{c}/environ", "rb") as fh:
                env = fh.read().split(b"\0")
        except OSError:
            continue
        if f"OMPI_COMM_WORLD_RANK={rank}".encode() in env:
            return c
    return None


def _alive(pids):
    alive = []
    for p in pids:
        try:
            with open(f"/proc/{p}/stat") as fh:
                if fh.read().rsplit(")", 1)[1].split()[0] != "Z":
                    alive.append(p)
        except OSError:
            pass
    return alive


def _armed(pid):
    """Whether sphpoisson's signal watcher runs in ``pid`` (SIGINT and SIGTERM blocked in the
    main thread, see sphpoisson.signals); before that the default actions apply."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            mask = int(next(ln for ln in fh if ln.startswith("SigBlk:")).split()[1], 16)
    except (OSError, StopIteration, ValueError):
        return False
    bits = (1 << (signal.SIGINT - 1)) | (1 << (signal.SIGTERM - 1))
    return mask & bits == bits


def _snapshot(out):
    """{relative path: bytes} of a directory, or None if it does not exist."""
    if not os.path.isdir(out):
        return None
    snap = {}
    for root, _, files in os.walk(out):
        for f in files:
            p = os.path.join(root, f)
            with open(p, "rb") as fh:
                snap[os.path.relpath(p, out)] = fh.read()
    return snap


def _complete(snap):
    """Whether a snapshot is a complete run output: marker, summary, index and every piece."""
    if not snap or ".sphpoisson-output" not in snap or "summary.json" not in snap:
        return False
    try:
        summary = json.loads(snap["summary.json"])
        if "solution.pvtu" in summary.get("files", []):
            root = ET.fromstring(snap["solution.pvtu"])
            pieces = [p.get("Source") for p in root.iter("Piece")]
            if not pieces or any(p not in snap for p in pieces) or "solution.pvd" not in snap:
                return False
            if not all(_piece_readable(snap[p]) for p in pieces):
                return False
    except (ValueError, ET.ParseError, KeyError):
        return False
    return True


def _piece_readable(data):
    """Whether a piece is whole: it ends as VTK's writer ends a file, and VTK's reader reads every
    array of it (the arrays are raw bytes: the file is not XML to parse)."""
    from sphpoisson.output import read_piece
    if not data.rstrip().endswith(b"</VTKFile>"):
        return False
    with tempfile.NamedTemporaryFile(suffix=".vtu") as f:
        f.write(data)
        f.flush()
        try:
            read_piece(f.name)
        except ValueError:
            return False
    return True


def _leftovers(parent, name):
    return sorted(f for f in os.listdir(parent)
                  if f.startswith(name + ".partial-") or f.startswith(name + ".old-") or f == f".{name}.lock")


def trial(args, parent, sig, target, delay):
    """One trial; returns its record.  Its job is killed if the trials are stopped meanwhile."""
    running = []
    try:
        return _trial(args, parent, sig, target, delay, running)
    except BaseException:
        for proc in running:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        raise


def _trial(args, parent, sig, target, delay, running):
    out = os.path.join(parent, "out")
    before = _snapshot(out)
    stale_before = _leftovers(parent, "out")
    listing = sorted(os.listdir(parent))
    proc = subprocess.Popen(_command(args, out), cwd=parent, env=_env(), stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    running.append(proc)
    t_start = time.perf_counter()
    deadline_start = t_start + delay
    pid = None
    ranks = []
    while time.perf_counter() < deadline_start and proc.poll() is None:
        ranks = _children(proc.pid) or ranks
        time.sleep(0.01)
    finished_first = proc.poll() is not None
    if not finished_first:
        ranks = _children(proc.pid)
        pid = proc.pid if target == "mpirun" else _rank_pid(proc.pid, int(target))
        if pid is None:                      # the ranks have not started yet: wait for them
            while pid is None and proc.poll() is None:
                time.sleep(0.01)
                pid = _rank_pid(proc.pid, int(target))
            ranks = _children(proc.pid)
        finished_first = proc.poll() is not None
    t_signal = time.perf_counter()
    armed = bool(ranks) and all(_armed(r) for r in ranks)
    if not finished_first:
        os.kill(pid, SIGNALS[sig])
    hung = False
    try:
        stdout, stderr = proc.communicate(timeout=args.hang)
    except subprocess.TimeoutExpired:
        hung = True
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
    t_exit = time.perf_counter()
    while _alive(ranks) and time.perf_counter() - t_exit < args.hang:   # orphaned ranks count too
        time.sleep(0.01)
    t_end = time.perf_counter()
    stranded = _alive(ranks)
    for p in stranded:
        os.kill(p, signal.SIGKILL)
    after = _snapshot(out)
    stderr = stderr.decode(errors="replace")
    messages = [ln for ln in stderr.splitlines() if ln.startswith("sphpoisson:")]
    state = "previous" if after == before else ("new" if _complete(after) else "BROKEN")
    left = sorted(set(_leftovers(parent, "out")) - set(stale_before))     # what this trial left
    others = sorted(set(os.listdir(parent)) - set(_leftovers(parent, "out")) - {"out"})
    expected_others = sorted(set(listing) - set(stale_before) - {"out"})
    rec = {"signal": sig, "target": target, "delay": round(delay, 3), "finished_first": finished_first,
           "armed": armed,
           "returncode": proc.returncode, "seconds_to_exit": round(t_end - t_signal, 3), "hung": hung,
           "stranded": len(stranded), "messages": messages, "state": state, "left": left,
           "outside_unchanged": others == expected_others
           and open(os.path.join(parent, SENTINEL)).read() == "the user's\n"}
    rec["ok"] = _verdict(args, rec)
    return rec


def _verdict(args, rec):
    """Whether a trial shows the properties (see the module docstring)."""
    if rec["hung"] or rec["stranded"] or rec["seconds_to_exit"] > args.deadline:
        return False
    if rec["state"] == "BROKEN" or not rec["outside_unchanged"]:
        return False
    if rec["finished_first"]:
        return rec["returncode"] == 0 and rec["state"] == "new" and not rec["left"]
    if rec["signal"] == "KILL":
        return True                   # leftovers allowed; the next run must remove them
    if rec["left"] or len(rec["messages"]) > 1:
        return False
    if not rec["armed"]:
        return True                   # signalled before sphpoisson started: the default action
    expected = 1 if rec["target"] == "mpirun" else 128 + SIGNALS[rec["signal"]]
    if rec["state"] == "new":         # it had published: the signal came while it was ending
        return rec["returncode"] in (0, expected)
    return len(rec["messages"]) == 1 and rec["returncode"] == expected


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=20, help="trials per signal and target (default 20)")
    p.add_argument("--n", type=int, default=512, help="particles per axis (default 512)")
    p.add_argument("--laplacian", default="fatehi_manzari")
    p.add_argument("--ranks", type=int, default=2)
    p.add_argument("--signals", default="INT,TERM,KILL")
    p.add_argument("--targets", default="0,1,mpirun")
    p.add_argument("--deadline", type=float, default=10.0, help="seconds a job may take to end (default 10)")
    p.add_argument("--hang", type=float, default=60.0, help="seconds after which a job counts as hung")
    p.add_argument("--seed", type=int, default=12)
    p.add_argument("--json", help="write every trial to this file")
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))     # stop the current trial's job too
    rng = random.Random(args.seed)
    parent = tempfile.mkdtemp(prefix="sphpoisson-faults-")
    with open(os.path.join(parent, SENTINEL), "w") as fh:
        fh.write("the user's\n")
    t0 = time.perf_counter()
    first = subprocess.run(_command(args, os.path.join(parent, "out")), cwd=parent, env=_env(),
                           capture_output=True, text=True)
    length = time.perf_counter() - t0
    if first.returncode != 0:
        sys.exit(f"the undisturbed run failed:\n{first.stderr}")
    print(f"undisturbed run: {length:.2f} s (n = {args.n}, {args.laplacian}, {args.ranks} ranks); "
          f"trials in {parent}", flush=True)
    plan = [(s, t) for s in args.signals.split(",") for t in args.targets.split(",")] * args.trials
    rng.shuffle(plan)
    records = []
    for k, (sig, target) in enumerate(plan):
        rec = trial(args, parent, sig, target, rng.uniform(0.0, length))
        records.append(rec)
        print(f"[{k + 1}/{len(plan)}] SIG{sig} to {'rank ' + target if target != 'mpirun' else 'mpirun'} "
              f"at {rec['delay']:.2f} s: exit {rec['returncode']} after {rec['seconds_to_exit']:.2f} s, "
              f"output {rec['state']}, left {rec['left'] or 'nothing'}, messages {len(rec['messages'])}"
              f"{' (finished before the signal)' if rec['finished_first'] else ''}"
              f"{' (before sphpoisson started)' if not rec['armed'] and not rec['finished_first'] else ''}"
              f"{'' if rec['ok'] else '  <-- FAILED'}", flush=True)
    # the run after the last trial removes whatever a SIGKILL left
    final = subprocess.run(_command(args, os.path.join(parent, "out")), cwd=parent, env=_env(),
                           capture_output=True, text=True)
    clean = final.returncode == 0 and not _leftovers(parent, "out") and _complete(_snapshot(os.path.join(parent, "out")))
    kills_left = [r for r in records if r["signal"] == "KILL" and r["left"]]
    print(f"\n{len(records)} trials: {sum(r['ok'] for r in records)} ok, {sum(not r['ok'] for r in records)} failed; "
          f"max time to exit {max(r['seconds_to_exit'] for r in records):.2f} s; "
          f"{sum(r['finished_first'] for r in records)} finished before the signal, "
          f"{sum(not r['armed'] and not r['finished_first'] for r in records)} signalled before sphpoisson started; "
          f"{len(kills_left)} SIGKILL trials left staging or a lock file; the run after the trials "
          f"{'removed all and published' if clean else 'FAILED to clean up'}")
    for sig in args.signals.split(","):
        for target in args.targets.split(","):
            rs = [r for r in records if r["signal"] == sig and r["target"] == target]
            if rs:
                codes = sorted({r["returncode"] for r in rs})
                print(f"  SIG{sig:4s} to {target:6s}: {len(rs)} trials, {sum(r['ok'] for r in rs)} ok, exit {codes}, "
                      f"max {max(r['seconds_to_exit'] for r in rs):.2f} s, states "
                      f"{sorted({r['state'] for r in rs})}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"undisturbed_seconds": length, "records": records, "final_run_clean": clean}, fh, indent=1)
    shutil.rmtree(parent, ignore_errors=True)
    return 0 if all(r["ok"] for r in records) and clean else 1


if __name__ == "__main__":
    sys.exit(main())
