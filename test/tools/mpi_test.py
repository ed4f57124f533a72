#!/usr/bin/env python3
"""The tools under mpirun (issue 29, examples/tool_mpi.h): one input, one story, the rows of one process.

1. pcl_mg_knn on a generated binary PCD (with NaN points and duplicates) and on --demo, alone and under
   mpiexec -np 2 and 3: exit 0, and the same rows digest as the run alone (kNN, kNN capped by -r, radius
   search); stdout's stage lines appear once (rank 0 alone writes stdout).
2. Errors every rank meets alike (a missing input that rank 0 reads, a bad flag, a truncated binary PCD, one
   whose points are all NaN): exit non-zero, exactly one "pcl_mg_knn:" line on stderr, naming no rank.
3. An error on one rank only, before the collective work (rank 1 of an MPMD job asks for CUDA): exit
   non-zero, one line, naming rank 1.
4. An error on one rank inside the collective work (rank 1 under a small address-space limit runs out of
   memory): the job ends (no hang: the timeout), exit non-zero, the failing rank's line names it.
   The PCD is read by every rank from its byte range; --mpi-read rank0, and an ASCII copy (read by rank 0
   and scattered), give the same digest.
5. pcl_mg_normals on the same PCD and on --demo, plain and --orient (with --crease, with --viewpoint),
   alone and under mpiexec -np 2 and 3: exit 0 and an output file equal to the run alone's, byte for byte;
   -radius under mpirun is one clear line; an output that cannot be written leaves no file behind.
6. pcl_mg_icp of a moved copy (binary PCDs, a NaN point) onto its original, reciprocal, alone and under
   mpiexec -np 2 and 3: exit 0, the transform and fitness lines of the run alone, the same output bytes on 2
   and 3 ranks; --demo the same; a source of fewer than 3 distinct points is one clear line.
7. pcl_mg_smooth on the PCD, on a binary PCD with a further field (intensity, kept as read) and on --demo,
   alone and under mpiexec -np 2 and 3: exit 0 and the output of the run alone, byte for byte; a bad -k
   under mpirun is one clear line.

  mpi_test.py BIN_DIR [WORK_DIR]

MPIEXEC (from CMake) names the launcher. CPU devices (PCL_MULTIGPU_DEVICES=cpu). Standard library only.
"""
import os
import re
import shutil
import struct
import subprocess
import sys
import tempfile
import random

TIMEOUT = 240
failures = []


def fail(name, why, detail=""):
    failures.append(name)
    print("FAIL %s: %s" % (name, why))
    if detail:
        print("  " + detail.strip()[-2500:].replace("\n", "\n  "))


def ok(name, note=""):
    print("ok   %s%s" % (name, (": " + note) if note else ""))


def env():
    e = dict(os.environ, PCL_MULTIGPU_DEVICES="cpu", OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
             OMPI_MCA_btl_vader_single_copy_mechanism="none")
    e.pop("PCL_MULTIGPU_TRACE", None)
    return e


def run(cmd):
    try:
        p = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env(), timeout=TIMEOUT)
        return p.returncode, p.stdout.decode(errors="replace"), p.stderr.decode(errors="replace")
    except subprocess.TimeoutExpired:
        return None, "", "timed out after %d s" % TIMEOUT


def mpi(np, args):
    return [MPIEXEC, "-np", str(np), "--oversubscribe"] + args


def digest(out):
    m = re.findall(r"Rows digest: ([0-9a-f]{16})", out)
    return m[0] if len(m) == 1 else None


def tool_lines(err, tool="pcl_mg_knn"):
    return [l for l in err.splitlines() if l.startswith(tool + ":")]


def same_file(a, b):
    try:
        with open(a, "rb") as fa, open(b, "rb") as fb:
            return fa.read() == fb.read()
    except OSError:
        return False


def write_pcd(path, n):
    """A binary PCD of n points: a noisy sphere and a plane, every 97th point NaN, every 50th a duplicate."""
    rng = random.Random(5)
    pts = []
    for i in range(n):
        if i % 50 == 49 and i > 100:
            pts.append(pts[i // 2])
            continue
        if i % 2:
            x, y, z = rng.gauss(0, 1), rng.gauss(0, 1), rng.gauss(0, 1)
            s = (x * x + y * y + z * z) ** 0.5 or 1.0
            pts.append((x / s + rng.gauss(0, 0.01), y / s, z / s))
        else:
            pts.append((rng.uniform(-2, 2), rng.uniform(-2, 2), -1.5 + rng.gauss(0, 0.005)))
    nan = float("nan")
    with open(path, "wb") as f:
        f.write(("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                 "WIDTH %d\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS %d\nDATA binary\n" % (n, n)).encode())
        for i, p in enumerate(pts):
            f.write(struct.pack("<fff", *(p if i % 97 != 3 else (nan, nan, nan))))


def same_output_on_ranks(tool, name, args, work):
    """tool with args (an input then options, or --demo N then options; the output path goes after the input
    or N), alone and under mpiexec -np 2 and 3: exit 0, one 'Wrote' line, and the run alone's output bytes."""
    def cmd_for(out_path):
        at = 2 if args[0] == "--demo" else 1
        return [tool] + args[:at] + [out_path] + args[at:]
    alone = os.path.join(work, "alone.pcd")
    rc, out, err = run(cmd_for(alone))
    if rc != 0 or not os.path.exists(alone):
        fail(name + ", alone", "exit %s" % rc, out + err)
        return
    for np in (2, 3):
        ranked = os.path.join(work, "ranks%d.pcd" % np)
        rc, out, err = run(mpi(np, cmd_for(ranked)))
        what = "%s, %d ranks" % (name, np)
        if rc != 0:
            fail(what, "exit %s" % rc, out + err)
        elif not same_file(alone, ranked):
            fail(what, "the output differs from the run alone's", out)
        elif out.count("Wrote ") != 1:
            fail(what, "stdout's lines do not appear once each", out)
        else:
            ok(what, "the same %d bytes" % os.path.getsize(ranked))


def main():
    global MPIEXEC
    if len(sys.argv) < 2:
        print(__doc__)
        return 2
    bindir = sys.argv[1]
    work = sys.argv[2] if len(sys.argv) > 2 else tempfile.mkdtemp(prefix="mpi_test_")
    shutil.rmtree(work, ignore_errors=True)
    os.makedirs(work)
    MPIEXEC = os.environ.get("MPIEXEC") or shutil.which("mpiexec") or shutil.which("mpirun")
    if not MPIEXEC:
        print("mpiexec not found")
        return 1
    knn = os.path.join(bindir, "pcl_mg_knn")
    pcd = os.path.join(work, "scan.pcd")
    write_pcd(pcd, 60000)

    ascii = os.path.join(work, "scan_ascii.pcd")
    with open(pcd, "rb") as f:
        raw = f.read()
    at = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    vals = struct.unpack("<%df" % ((len(raw) - at) // 4), raw[at:])
    with open(ascii, "w") as f:
        f.write(raw[:at].decode().replace("DATA binary", "DATA ascii"))
        for i in range(0, len(vals), 3):
            f.write("%r %r %r\n" % vals[i:i + 3])
    truncated = os.path.join(work, "truncated.pcd")
    with open(truncated, "wb") as f:
        f.write(raw[:at + 12 * 1000 + 5])
    all_nan = os.path.join(work, "nan.pcd")
    with open(all_nan, "wb") as f:
        f.write(raw[:at].replace(b"WIDTH 60000", b"WIDTH 10").replace(b"POINTS 60000", b"POINTS 10") + struct.pack("<f", float("nan")) * 30)

    # 1. The same rows over 1, 2 and 3 ranks.
    for name, args in [("pcd kNN k=10", [pcd, "-k", "10"]), ("pcd kNN k=40 capped", [pcd, "-k", "40", "-r", "0.08"]),
                       ("pcd radius", [pcd, "-r", "0.05"]), ("demo kNN k=16", ["--demo", "150000"]),
                       ("pcd kNN k=10, rank 0 reads", [pcd, "-k", "10", "--mpi-read", "rank0"]), ("ascii pcd kNN k=10", [ascii, "-k", "10"])]:
        rc, out, err = run([knn] + args)
        want = digest(out)
        if rc != 0 or not want:
            fail(name + ", alone", "exit %s, digest %s" % (rc, want), out + err)
            continue
        for np in (2, 3):
            rc, out, err = run(mpi(np, [knn] + args))
            got = digest(out)
            what = "%s, %d ranks" % (name, np)
            if rc != 0:
                fail(what, "exit %s" % rc, out + err)
            elif got != want:
                fail(what, "rows digest %s, alone %s" % (got, want), out)
            elif out.count("Devices:") != 1 or out.count("Exchange:") != 1:
                fail(what, "stdout's lines do not appear once each", out)
            else:
                ok(what, "digest " + got)

    # 2. Errors every rank meets alike: one line, no rank named.
    for name, args in [("missing input", [os.path.join(work, "none.pcd")]), ("bad flag", ["--demo", "1000", "-k", "0"]),
                       ("--compare under mpirun", ["--demo", "1000", "--compare"]), ("truncated binary pcd", [truncated]),
                       ("all-NaN binary pcd", [all_nan]), ("bad --mpi-read", [pcd, "--mpi-read", "all"])]:
        rc, out, err = run(mpi(3, [knn] + args))
        lines = tool_lines(err)
        if rc in (0, None) or len(lines) != 1 or re.search(r"rank \d+ of", lines[0]):
            fail(name, "exit %s, %d tool lines" % (rc, len(lines)), err)
        else:
            ok(name, lines[0])

    # 3. One rank's own error before the collective work: told once, by that rank.
    rc, out, err = run([MPIEXEC, "--oversubscribe", "-np", "1", knn, "--demo", "1000", ":", "-np", "1", knn, "--demo", "1000", "--devices", "cuda"])
    lines = tool_lines(err)
    if rc in (0, None) or len(lines) != 1 or "rank 1 of 2" not in lines[0]:
        fail("one rank's bad devices", "exit %s, lines %s" % (rc, lines), err)
    else:
        ok("one rank's bad devices", lines[0])

    # 4. One rank out of memory inside the collective work: the job ends, the rank named.
    sh = shutil.which("sh")
    rc, out, err = run([MPIEXEC, "--oversubscribe", "-np", "1", knn, "--demo", "3000000", ":", "-np", "1", sh, "-c",
                        "ulimit -v 800000; exec \"$0\" --demo 3000000", knn])
    lines = tool_lines(err)
    if rc is None:
        fail("one rank out of memory", "the job hung", err)
    elif rc == 0 or not any("rank 1 of 2: out of memory" in l for l in lines):
        fail("one rank out of memory", "exit %s, lines %s" % (rc, lines), out + err)
    else:
        ok("one rank out of memory", "exit %d: %s" % (rc, lines[0]))

    # 5. pcl_mg_normals: the output of one process, byte for byte.
    normals = os.path.join(bindir, "pcl_mg_normals")
    for name, args in [("normals k=12", [pcd, "-k", "12"]), ("normals oriented", [pcd, "-k", "10", "--orient"]),
                       ("normals oriented, crease, viewpoint", [pcd, "-k", "14", "--orient", "-ko", "8", "--crease", "--viewpoint", "0,0,9"]),
                       ("normals demo oriented", ["--demo", "120000", "-k", "16", "--orient"])]:
        same_output_on_ranks(normals, name, args, work)
    rc, out, err = run(mpi(2, [normals, pcd, os.path.join(work, "r.pcd"), "-radius", "0.1"]))
    lines = tool_lines(err, "pcl_mg_normals")
    if rc in (0, None) or len(lines) != 1 or "-radius" not in lines[0]:
        fail("normals -radius under mpirun", "exit %s, lines %s" % (rc, lines), err)
    else:
        ok("normals -radius under mpirun", lines[0])
    blocked = os.path.join(work, "no_such_dir", "out.pcd")
    rc, out, err = run(mpi(2, [normals, pcd, blocked, "-k", "8"]))
    lines = tool_lines(err, "pcl_mg_normals")
    if rc in (0, None) or len(lines) != 1 or os.path.exists(blocked):
        fail("normals into a missing folder", "exit %s, lines %s" % (rc, lines), err)
    else:
        ok("normals into a missing folder", lines[0])

    # 6. pcl_mg_icp: the transform of one process, one output for every rank count.
    icp = os.path.join(bindir, "pcl_mg_icp")
    tgt_pts = []
    with open(pcd, "rb") as f:
        raw = f.read()
    at = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    vals = struct.unpack("<%df" % ((len(raw) - at) // 4), raw[at:])
    import math
    c, s_ = math.cos(math.radians(2)), math.sin(math.radians(2))
    src_pts = []
    for i in range(0, len(vals), 6):  # every other point, moved
        x, y, z = vals[i:i + 3]
        src_pts.append((c * x - s_ * y + 0.01, s_ * x + c * y - 0.02, z + 0.01))
    def write_xyz_pcd(path, pts):
        with open(path, "wb") as f:
            f.write(("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                     "WIDTH %d\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS %d\nDATA binary\n" % (len(pts), len(pts))).encode())
            for p in pts:
                f.write(struct.pack("<fff", *p))
    moved = os.path.join(work, "moved.pcd")
    write_xyz_pcd(moved, src_pts)
    two = os.path.join(work, "two.pcd")
    write_xyz_pcd(two, [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)])
    def summary(text):
        return [l for l in text.splitlines() if l.strip().startswith(("Fitness", "0.", "-0.", "1.", "-1."))]
    alone = os.path.join(work, "icp_alone.pcd")
    rc, out, err = run([icp, moved, pcd, alone, "-d", "0.2", "--reciprocal"])
    if rc != 0 or len(summary(out)) != 5:
        fail("icp alone", "exit %s, %d summary lines" % (rc, len(summary(out))), out + err)
    else:
        want = summary(out)
        outs = {}
        for np in (2, 3):
            ranked = os.path.join(work, "icp_ranks%d.pcd" % np)
            rc, o2, e2 = run(mpi(np, [icp, moved, pcd, ranked, "-d", "0.2", "--reciprocal"]))
            what = "icp, %d ranks" % np
            if rc != 0:
                fail(what, "exit %s" % rc, o2 + e2)
            elif [l.replace("\x1b[0;m", "") for l in summary(o2.replace("\x1b[0;m", ""))] != want:
                fail(what, "the transform or fitness differs from the run alone's", o2 + "\n---\n" + out)
            else:
                outs[np] = ranked
                ok(what, "the transform and fitness of the run alone")
        if len(outs) == 2:
            if same_file(outs[2], outs[3]):
                ok("icp output on 2 and 3 ranks", "the same %d bytes" % os.path.getsize(outs[2]))
            else:
                fail("icp output on 2 and 3 ranks", "the outputs differ")
    rc, out, err = run([icp, "--demo", "20000", os.path.join(work, "demo_alone.pcd"), "-d", "0.1", "--reciprocal"])
    want = summary(out)
    for np in (2, 3):
        rc2, o2, e2 = run(mpi(np, [icp, "--demo", "20000", os.path.join(work, "demo_%d.pcd" % np), "-d", "0.1", "--reciprocal"]))
        o2 = o2.replace("\x1b[0;m", "")
        what = "icp --demo, %d ranks" % np
        if rc != 0 or rc2 != 0 or len(want) != 5 or summary(o2) != want or "Error against the true pose" not in o2:
            fail(what, "exit %s / %s, the summary differs from the run alone's" % (rc, rc2), o2 + e2 + "\n---\n" + out)
        else:
            ok(what, "the transform and fitness of the run alone")
    for name, args in [("icp on fewer than 3 distinct points", [two, pcd, os.path.join(work, "t.pcd")])]:
        rc, out, err = run(mpi(2, [icp] + args))
        lines = tool_lines(err, "pcl_mg_icp")
        if rc in (0, None) or len(lines) != 1 or re.search(r"rank \d+ of", lines[0]):
            fail(name, "exit %s, lines %s" % (rc, lines), err)
        else:
            ok(name, lines[0])

    # 7. pcl_mg_smooth: the output of one process, byte for byte, every field kept.
    smooth = os.path.join(bindir, "pcl_mg_smooth")
    fielded = os.path.join(work, "fielded.pcd")
    with open(pcd, "rb") as f:
        raw = f.read()
    at = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    n_pts = (len(raw) - at) // 12
    with open(fielded, "wb") as f:
        f.write(("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
                 "COUNT 1 1 1 1\nWIDTH %d\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS %d\nDATA binary\n" % (n_pts, n_pts)).encode())
        for i in range(n_pts):
            f.write(raw[at + 12 * i:at + 12 * i + 12] + struct.pack("<f", 0.25 * (i % 13)))
    for name, args in [("smooth k=20", [pcd, "-k", "20", "-iterations", "8"]),
                       ("smooth with a field, alpha 1, sigma inf", [fielded, "-k", "12", "-alpha", "1", "-sigma", "inf", "-iterations", "5"]),
                       ("smooth demo", ["--demo", "60000", "-k", "30", "-iterations", "6"])]:
        same_output_on_ranks(smooth, name, args, work)
    rc, out, err = run(mpi(2, [smooth, pcd, os.path.join(work, "s.pcd"), "-k", "200"]))
    lines = tool_lines(err, "pcl_mg_smooth")
    if rc in (0, None) or len(lines) != 1 or "-k" not in lines[0] or re.search(r"rank \d+ of", lines[0]):
        fail("smooth -k 200 under mpirun", "exit %s, lines %s" % (rc, lines), err)
    else:
        ok("smooth -k 200 under mpirun", lines[0])

    print("%d failure(s)" % len(failures))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
