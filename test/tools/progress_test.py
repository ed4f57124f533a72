#!/usr/bin/env python3
"""The tools' progress bars (issue 30, examples/tool_progress.h): a bar on stderr for every stage that runs
more than about two seconds, redrawn in place ('\\r') at most ten times a second, only when stderr is a
terminal; redirected, the stage lines alone.

1. Redirected (stdout and stderr to files): pcl_mg_normals --demo 1000000 --orient, pcl_mg_segment --demo
   400000 and pcl_mg_icp --demo 100000, whose stages run seconds each on a CPU: exit 0, nothing on stderr,
   no '\\r' and no bar frame anywhere, and every stage's line on stdout.
2. Under a pseudo-terminal (stderr on it, stdout to a file): pcl_mg_normals again: every stage of more than
   2.5 s drew its bar (frames "name [=====>   ]  45%  ..."), no faster than ten frames a second, and took it
   away at its end; stdout holds the same stage lines, still without '\\r'. Where this machine is so fast that
   no stage lasts 2.5 s, the cloud is made larger (up to 16M points).
3. A short run under the pseudo-terminal (pcl_mg_normals --demo 20000): no bar at all.

  progress_test.py BIN_DIR [WORK_DIR]

CPU devices (PCL_MULTIGPU_DEVICES=cpu, set here too): the stages are long enough for a bar. Standard library
only (pty, select).
"""
import os
import pty
import re
import select
import shutil
import subprocess
import sys
import tempfile
import time

TIMEOUT = 240
FRAME = re.compile(rb"\r([^\r\n]*?) \[[=> <]+\][^\r\n]*?\d+ s")
BAR_CHARS = re.compile(rb"\[[=> <]{6,}\]")

failures = []


def fail(name, why, detail=""):
    failures.append(name)
    print("FAIL %s: %s" % (name, why))
    if detail:
        print("  " + detail.strip()[-1500:].replace("\n", "\n  "))


def ok(name, note=""):
    print("ok   %s%s" % (name, (": " + note) if note else ""))


def env():
    e = dict(os.environ, PCL_MULTIGPU_DEVICES="cpu")
    e.pop("PCL_MULTIGPU_TRACE", None)
    return e


def run_redirected(cmd, work, tag):
    """Exit status, stdout and stderr (bytes) of cmd with both written to files."""
    out_path, err_path = os.path.join(work, tag + ".out"), os.path.join(work, tag + ".err")
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        rc = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=env(), timeout=TIMEOUT).returncode
    with open(out_path, "rb") as f:
        o = f.read()
    with open(err_path, "rb") as f:
        e = f.read()
    return rc, o, e


def run_on_pty(cmd, work, tag):
    """Exit status, stdout (a file) and what the tool wrote on stderr (a pseudo-terminal), with the time each
    chunk of the latter came (seconds from the start)."""
    out_path = os.path.join(work, tag + ".out")
    master, slave = pty.openpty()
    t0 = time.time()
    with open(out_path, "wb") as out:
        p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=slave, env=env())
        os.close(slave)
        chunks = []
        while True:
            if time.time() - t0 > TIMEOUT:
                p.kill()
                break
            r, _, _ = select.select([master], [], [], 0.5)
            if r:
                try:
                    data = os.read(master, 65536)
                except OSError:  # the slave side closed (Linux: EIO)
                    break
                if not data:
                    break
                chunks.append((time.time() - t0, data))
            elif p.poll() is not None:
                break
        rc = p.wait()
    os.close(master)
    with open(out_path, "rb") as f:
        o = f.read()
    return rc, o, chunks


def check_clean_lines(name, out, err, want):
    """Redirected: exit 0 checked by the caller; nothing on stderr, no '\\r' or bar in stdout, every wanted line."""
    if err:
        return fail(name, "%d bytes on stderr, want none" % len(err), err.decode(errors="replace"))
    if b"\r" in out:
        return fail(name, "a '\\r' in stdout (a bar frame in a log)", repr(out[:800]))
    if BAR_CHARS.search(out):
        return fail(name, "a bar in stdout", out.decode(errors="replace"))
    text = out.decode(errors="replace")
    for w in want:
        if not re.search(w, text, re.M):
            return fail(name, "stdout has no line matching %r" % w, text)
    ok(name, "%d lines, no '\\r'" % text.count("\n"))
    return True


NORMALS_LINES = [r"^\[1/2\] normals \(k=16\): [\d,]+ points in [\d.]+ ms$",
                 r"^\[2/2\] orientation \(k=12\): [\d.]+ ms \(graph [\d.]+ ms, forest [\d.]+ ms, \d+ rounds",
                 r"^Wrote .*\.pcd \(\d+ points with normals\)$"]
SEGMENT_LINES = [r"^  graph: [\d.]+ ms$", r"^  protrusion function: [\d.]+ ms$", r"^  salient points: [\d.]+ ms$",
                 r"^  cuts: [\d.]+ ms$", r"^  boundaries: [\d.]+ ms$", r"^  merge: [\d.]+ ms$", r"^\d+ parts in [\d.]+ ms",
                 r"^Wrote .*\.ply$"]

ICP_LINES = [r"^ICP: \d+ iterations in [\d.]+ ms$", r"^Wrote .*\.pcd"]


def stage_ms(out):
    """{stage name: ms} from pcl_mg_normals' two stage lines."""
    text = out.decode(errors="replace")
    got = {}
    m = re.search(r"^(\[1/2\] normals \(k=16\)): [\d,]+ points in ([\d.]+) ms$", text, re.M)
    if m:
        got[m.group(1)] = float(m.group(2))
    m = re.search(r"^(\[2/2\] orientation \(k=12\)): ([\d.]+) ms", text, re.M)
    if m:
        got[m.group(1)] = float(m.group(2))
    return got


def main():
    args = sys.argv[1:]
    if not args:
        print(__doc__)
        return 2
    bindir = os.path.abspath(args[0])
    for t in ("pcl_mg_normals", "pcl_mg_segment"):
        if not os.access(os.path.join(bindir, t), os.X_OK):
            print("FAIL: no tool %s in %s" % (t, bindir))
            return 1
    work = os.path.abspath(args[1]) if len(args) > 1 else tempfile.mkdtemp(prefix="progress_test_")
    shutil.rmtree(work, ignore_errors=True)
    os.makedirs(work)
    normals, segment = os.path.join(bindir, "pcl_mg_normals"), os.path.join(bindir, "pcl_mg_segment")

    # 1. Redirected: the stage lines alone.
    t0 = time.time()
    rc, out, err = run_redirected([normals, "--demo", "1000000", os.path.join(work, "n.pcd"), "--orient"], work, "normals")
    if rc != 0:
        fail("redirected/pcl_mg_normals", "exit %d" % rc, (out + err).decode(errors="replace"))
    else:
        check_clean_lines("redirected/pcl_mg_normals", out, err, NORMALS_LINES)
    rc, out, err = run_redirected([segment, "--demo", "400000", os.path.join(work, "s.ply")], work, "segment")
    if rc != 0:
        fail("redirected/pcl_mg_segment", "exit %d" % rc, (out + err).decode(errors="replace"))
    else:
        check_clean_lines("redirected/pcl_mg_segment", out, err, SEGMENT_LINES)
    icp = os.path.join(bindir, "pcl_mg_icp")
    if os.access(icp, os.X_OK):
        rc, out, err = run_redirected([icp, "--demo", "100000", os.path.join(work, "a.pcd")], work, "icp")
        if rc != 0:
            fail("redirected/pcl_mg_icp", "exit %d" % rc, (out + err).decode(errors="replace"))
        else:
            check_clean_lines("redirected/pcl_mg_icp", out, err, ICP_LINES)
    print("     (redirected runs: %.1f s)" % (time.time() - t0))

    # 2. On a terminal: a bar for every stage over 2.5 s, at most ~10 frames a second, taken away at its end.
    name = "terminal/pcl_mg_normals"
    n = 1000000
    while True:
        rc, out, chunks = run_on_pty([normals, "--demo", str(n), os.path.join(work, "t.pcd"), "--orient"], work, "pty")
        stream = b"".join(c for _, c in chunks)
        if rc != 0:
            fail(name, "exit %d" % rc, (out + stream).decode(errors="replace"))
            break
        times = stage_ms(out)
        long_ones = [s for s, ms in times.items() if ms >= 2500]
        if len(times) != 2:
            fail(name, "stdout lacks the stage lines", out.decode(errors="replace"))
            break
        if not long_ones and n < 16000000:  # a fast machine: a larger cloud
            n *= 4
            continue
        frames = FRAME.findall(stream)
        why = None
        for s in long_ones:
            mine = [f for f in frames if f.startswith(s.encode ())]
            if not mine:
                why = "stage %r took %.0f ms and drew no bar" % (s, times[s])
                break
            # At most 10 frames a second after the first 2 s (a few more for the clock's edges).
            most = 10 * max(0.0, times[s] / 1000.0 - 2.0) + 5
            if len(mine) > most:
                why = "stage %r drew %d frames in %.0f ms, more than %d" % (s, len(mine), times[s], most)
                break
        if why is None and not long_ones:
            why = "no stage lasted 2.5 s even at %d points: %s" % (n, times)
        if why is None and not re.search(rb"\r {10,}\r$", stream):
            why = "the last bar was not taken away (the stream does not end in '\\r' + spaces + '\\r')"
        if why is None and (b"\r" in out or BAR_CHARS.search(out)):
            why = "a bar frame in stdout (a file)"
        if why is None:
            missing = [w for w in NORMALS_LINES if not re.search(w, out.decode(errors="replace"), re.M)]
            if missing:
                why = "stdout has no line matching %r" % missing[0]
        if why:
            fail(name, why, repr(stream[:1500]) + "\n" + out.decode(errors="replace"))
        else:
            ok(name, "%d points; %s; %d frames" % (n, ", ".join("%s %.0f ms" % (s, t) for s, t in times.items()), len(frames)))
        break

    # 3. A short run on a terminal: no bar at all.
    name = "terminal/short_run"
    rc, out, chunks = run_on_pty([normals, "--demo", "20000", os.path.join(work, "short.pcd")], work, "short")
    stream = b"".join(c for _, c in chunks)
    if rc != 0:
        fail(name, "exit %d" % rc, (out + stream).decode(errors="replace"))
    elif stream:
        fail(name, "%d bytes on the terminal for a run of well under 2 s, want none" % len(stream), repr(stream[:400]))
    else:
        ok(name, "nothing on the terminal")

    print("%d failed" % len(failures) if failures else "all passed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
