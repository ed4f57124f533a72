#!/usr/bin/env python3
"""The six tools against a generated matrix of bad files, bad flags and failing writes (issue 33).

Every bad case must end with exit status 1 (no signal, within the timeout), exactly one line on stderr that
names the tool and the file or flag at fault, the input and an earlier output byte for byte unchanged, and
no temporary file left in the output's folder. Exactly one line, not "at least one": the tools promise one
line per error (tool_args.h, printErrorLine), and a second line is how a crash report or a library message
leaks through. A command-line error's line also carries the usage.

The good cases must exit 0 with an output that is whole and right: it is read back here (our own readers of
the PCD and PLY files the tools write) and checked against the input: point counts, fields, NaN points kept
where they were, normals of unit length, a known ICP pose recovered, a geodesic path that joins its two
endpoints, a segmentation label for every point.

  tool_matrix.py BIN_DIR [WORK_DIR] [-k PATTERN]    (PATTERN: run only the cases whose name holds it)

PCL_MULTIGPU_DEVICES is set to cpu (except in the cases that check the default pool). Standard library only.
"""
import hashlib
import math
import os
import resource
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time

TIMEOUT = 60  # seconds a case may take; a directory or FIFO given as input used to hang for ever

TOOLS = ["pcl_mg_knn", "pcl_mg_normals", "pcl_mg_smooth", "pcl_mg_icp", "pcl_mg_geodesic", "pcl_mg_segment"]


# ---------------------------------------------------------------------------------------------------
# Files

def surface(n_side=30):
    """A smooth open surface of n_side^2 points (connected, no two points alike)."""
    pts = []
    for i in range(n_side):
        for j in range(n_side):
            x, y = i / (n_side - 1) * 2 - 1, j / (n_side - 1) * 2 - 1
            pts.append((x, y, 0.2 * math.sin(2 * x) * math.cos(2 * y)))
    return pts


def moved(pts, deg=2.0, t=(0.01, -0.005, 0.005)):
    """pts rotated by deg about z and translated by t."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [(c * x - s * y + t[0], s * x + c * y + t[1], z + t[2]) for x, y, z in pts]


def pcd_header(n, fields=("x", "y", "z"), sizes=None, types=None, data="ascii", width=None):
    nf = len(fields)
    sizes = sizes or ["4"] * nf
    types = types or ["F"] * nf
    return ("# .PCD v0.7\nVERSION 0.7\nFIELDS %s\nSIZE %s\nTYPE %s\nCOUNT %s\nWIDTH %d\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS %d\nDATA %s\n" % (" ".join(fields), " ".join(sizes), " ".join(types),
                                                               " ".join(["1"] * nf), n if width is None else width,
                                                               n if width is None else width, data))


def pcd_ascii(pts, claim=None, fields="x y z"):
    n = len(pts) if claim is None else claim
    return (pcd_header(n, fields.split()) + "".join(" ".join(str(v) for v in p) + "\n" for p in pts)).encode()


def pcd_binary(pts, claim=None, double=False):
    n = len(pts) if claim is None else claim
    if double:
        h = pcd_header(n, sizes=["8"] * 3, data="binary")
        return h.encode() + b"".join(struct.pack("<3d", *p) for p in pts)
    return pcd_header(n, data="binary").encode() + b"".join(struct.pack("<3f", *p) for p in pts)


def lzf_literal(raw):
    """LZF data that holds raw as literal runs only (a valid stream for PCL's lzfDecompress)."""
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def pcd_compressed(pts, raw_claim=None, cut=0):
    """A binary_compressed PCD: the fields one after the other (PCL's layout), LZF-compressed."""
    raw = b"".join(struct.pack("<%df" % len(pts), *[p[a] for p in pts]) for a in range(3))
    comp = lzf_literal(raw)
    body = struct.pack("<II", len(comp), len(raw) if raw_claim is None else raw_claim) + comp
    return pcd_header(len(pts), data="binary_compressed").encode() + (body[:-cut] if cut else body)


def pcd_rgb(pts):
    """x y z rgb intensity (binary): the fields a smoothing must keep."""
    h = pcd_header(len(pts), fields=("x", "y", "z", "rgb", "intensity"), types=["F", "F", "F", "U", "F"], data="binary")
    return h.encode() + b"".join(struct.pack("<3fIf", p[0], p[1], p[2], 0x00ff8000 + i, float(i)) for i, p in enumerate(pts))


def ply_ascii(pts, claim=None, faces=None, vtype="float"):
    n = len(pts) if claim is None else claim
    h = "ply\nformat ascii 1.0\nelement vertex %d\nproperty %s x\nproperty %s y\nproperty %s z\n" % (n, vtype, vtype, vtype)
    if faces is not None:
        h += "element face %d\nproperty list uchar int vertex_indices\n" % len(faces)
    h += "end_header\n"
    body = "".join("%r %r %r\n" % p for p in pts)
    if faces:
        body += "".join("%d %s\n" % (len(f), " ".join(map(str, f))) for f in faces)
    return (h + body).encode()


def ply_binary(pts, claim=None, fmt="binary_little_endian", vtype="float"):
    n = len(pts) if claim is None else claim
    h = ("ply\nformat %s 1.0\nelement vertex %d\nproperty %s x\nproperty %s y\nproperty %s z\n"
         "end_header\n" % (fmt, n, vtype, vtype, vtype))
    code = ("<" if fmt == "binary_little_endian" else ">") + ("3d" if vtype == "double" else "3f")
    return h.encode() + b"".join(struct.pack(code, *p) for p in pts)


def faces_only_ply():
    return (b"ply\nformat ascii 1.0\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
            b"3 0 1 2\n3 1 2 3\n")


def xyz(pts, normals=False):
    return "".join(" ".join(str(v) for v in (p + ((0.0, 0.0, 1.0) if normals else ()))) + "\n" for p in pts).encode()


def off(pts, claim=None, faces=((0, 1, 2),)):
    n = len(pts) if claim is None else claim
    return ("OFF\n%d %d 0\n" % (n, len(faces)) + "".join("%r %r %r\n" % p for p in pts) +
            "".join("%d %s\n" % (len(f), " ".join(map(str, f))) for f in faces)).encode()


NAN = (float("nan"),) * 3


def make_files(d):
    """Writes the good and bad inputs into d; returns (good, bad) as {name: path}."""
    pts = surface()
    good = {
        "ascii.pcd": pcd_ascii(pts),
        "binary.pcd": pcd_binary(pts),
        "compressed.pcd": pcd_compressed(pts),
        "double.pcd": pcd_binary(pts, double=True),
        "rgb.pcd": pcd_rgb(pts),
        "crlf.pcd": pcd_ascii(pts).replace(b"\n", b"\r\n"),
        "ascii.ply": ply_ascii(pts),
        "binary.ply": ply_binary(pts),
        "big_endian.ply": ply_binary(pts, fmt="binary_big_endian"),
        "double.ply": ply_binary(pts, vtype="double"),
        "mesh.ply": ply_ascii(pts, faces=[(0, 1, 30), (1, 31, 30)]),
        "cloud.xyz": xyz(pts),
        "normals.xyz": xyz(pts, normals=True),
        "mesh.off": off(pts),
        "halfnan.pcd": pcd_ascii([p if i % 2 else NAN for i, p in enumerate(pts)]),
        "one_inf.pcd": pcd_ascii([p if i != 4 else (float("inf"), 0.0, 0.0) for i, p in enumerate(pts)]),
    }
    bad = {
        "empty.pcd": b"",
        "header_only.pcd": pcd_ascii([]),
        "truncated.pcd": pcd_binary(pts)[: -len(pts) * 6],
        "overclaimed.pcd": pcd_ascii(pts, claim=len(pts) + 100),
        "overclaimed_binary.pcd": pcd_binary(pts, claim=len(pts) + 1),
        "overclaimed_huge.pcd": pcd_binary(pts, claim=2147483647),
        "underclaimed.pcd": pcd_ascii(pts, claim=len(pts) - 10),
        "points_not_width.pcd": pcd_ascii(pts).replace(b"POINTS 900", b"POINTS 800"),
        "width_abc.pcd": pcd_ascii(pts).replace(b"WIDTH 900", b"WIDTH abc"),
        "nonnumeric.pcd": pcd_ascii(pts[:10] + [(0.1, "abc", 0.3)] + pts[10:]),
        "hexfloat.pcd": pcd_ascii(pts[:10] + [(0.1, "0x1p3", 0.3)] + pts[10:]),
        "blank_line.pcd": pcd_ascii(pts[:10] + [("", "", "   ")] + pts[10:-1]),
        "short_row.pcd": pcd_ascii(pts[:10] + [(0.1, 0.2)] + pts[11:]),
        "nan_only.pcd": pcd_ascii([NAN] * 50),
        "no_xyz.pcd": pcd_ascii([(1.0, 2.0)] * 20, fields="a b"),
        "garbage.pcd": bytes(range(256)) * 8,
        "compressed_truncated.pcd": pcd_compressed(pts, cut=100),
        "compressed_bad_size.pcd": pcd_compressed(pts, raw_claim=1234),
        "empty.ply": b"",
        "header_only.ply": ply_ascii([]),
        "truncated_header.ply": ply_ascii(pts)[:40],
        "overcount.ply": ply_ascii(pts, claim=len(pts) + 50),
        "undercount.ply": ply_ascii(pts, claim=len(pts) - 50),
        "overcount_binary.ply": ply_binary(pts, claim=len(pts) + 1),
        "undercount_binary.ply": ply_binary(pts, claim=len(pts) - 3),
        "count_negative.ply": ply_ascii(pts).replace(b"element vertex 900", b"element vertex -5"),
        "faces_only.ply": faces_only_ply(),
        "nonnumeric.ply": ply_ascii(pts[:5] + [(0.0, float("inf"), 1.0)] + pts[5:]).replace(b"inf", b"x1"),
        "nan_only.ply": ply_ascii([NAN] * 50),
        "missing_faces.ply": ply_ascii(pts, faces=[(0, 1, 2)] * 5)[:-20],
        "empty.xyz": b"# nothing\n\n",
        "nonnumeric.xyz": xyz(pts[:3]) + b"1 2 three\n" + xyz(pts[3:]),
        "columns.xyz": xyz(pts[:3]) + b"1 2 3 4\n",
        "two_columns.xyz": b"1 2\n3 4\n5 6\n",
        "rgb.xyz": "".join("%r %r %r 255 128 0\n" % p for p in pts).encode(),
        "nan_only.xyz": b"nan nan nan\n" * 10,
        "truncated.off": off(pts, claim=len(pts) + 5),
        "no_vertices.off": b"OFF\n0 0 0\n",
        "not_off.off": b"PLY\n1 2 3\n",
        "unknown.txt": xyz(pts),
    }
    paths = ({}, {})
    for i, group in enumerate((good, bad)):
        for name, data in group.items():
            p = os.path.join(d, name)
            with open(p, "wb") as f:
                f.write(data)
            paths[i][name] = p
    # A directory, a FIFO, a device, a symbolic link loop and a missing file named like clouds.
    os.mkdir(os.path.join(d, "directory.pcd"))
    paths[1]["directory.pcd"] = os.path.join(d, "directory.pcd")
    os.mkfifo(os.path.join(d, "fifo.pcd"))
    paths[1]["fifo.pcd"] = os.path.join(d, "fifo.pcd")
    os.symlink("/dev/zero", os.path.join(d, "device.pcd"))
    paths[1]["device.pcd"] = os.path.join(d, "device.pcd")
    os.symlink("loop.pcd", os.path.join(d, "loop.pcd"))
    paths[1]["loop.pcd"] = os.path.join(d, "loop.pcd")
    paths[1]["missing.pcd"] = os.path.join(d, "missing.pcd")
    if os.geteuid() != 0:  # root reads it anyway
        p = os.path.join(d, "unreadable.pcd")
        with open(p, "wb") as f:
            f.write(pcd_binary(pts))
        os.chmod(p, 0)
        paths[1]["unreadable.pcd"] = p
    return paths


# ---------------------------------------------------------------------------------------------------
# Reading back what the tools write (binary PCD, binary or ASCII PLY)

PCD_CODES = {("F", 4): "f", ("F", 8): "d", ("U", 1): "B", ("I", 1): "b", ("U", 2): "H", ("I", 2): "h",
             ("U", 4): "I", ("I", 4): "i"}
PLY_CODES = {"float": "f", "float32": "f", "double": "d", "float64": "d", "uchar": "B", "uint8": "B", "char": "b",
             "int8": "b", "ushort": "H", "uint16": "H", "short": "h", "int16": "h", "uint": "I", "uint32": "I",
             "int": "i", "int32": "i"}


def read_cloud(path):
    """(field names, rows of values, extra): the points of a file a tool wrote. extra: the number of edges of
    a PLY polyline. Raises ValueError on anything malformed or short."""
    with open(path, "rb") as f:
        data = f.read()
    if data.startswith(b"ply"):
        end = data.index(b"end_header\n") + len(b"end_header\n")
        head = data[:end].decode().split("\n")
        fmt, elems = None, []
        for line in head:
            w = line.split()
            if not w:
                continue
            if w[0] == "format":
                fmt = w[1]
            elif w[0] == "element":
                elems.append([w[1], int(w[2]), []])
            elif w[0] == "property":
                elems[-1][2].append((w[-1], w[1]))
        vert = [e for e in elems if e[0] == "vertex"][0]
        names = [p[0] for p in vert[2]]
        if fmt == "ascii":
            lines = data[end:].decode().split("\n")
            rows = [tuple(float(v) for v in lines[i].split()) for i in range(vert[1])]
            if any(len(r) != len(names) for r in rows):
                raise ValueError("a vertex line of the wrong length")
            edges = [e for e in elems if e[0] == "edge"]
            n_edges = edges[0][1] if edges else 0
            if len([l for l in lines[vert[1]:] if l.strip()]) != n_edges:
                raise ValueError("the edges do not match their count")
            return names, rows, n_edges
        code = "<" + "".join(PLY_CODES[p[1]] for p in vert[2])
        step = struct.calcsize(code)
        body = data[end:]
        if len(body) != step * vert[1] or fmt != "binary_little_endian" or len(elems) != 1:
            raise ValueError("the PLY data is %d bytes, want %d" % (len(body), step * vert[1]))
        return names, [struct.unpack_from(code, body, i * step) for i in range(vert[1])], 0
    end = data.index(b"DATA binary\n") + len(b"DATA binary\n")
    hdr = {}
    for line in data[:end].decode().split("\n"):
        w = line.split()
        if w and not w[0].startswith("#"):
            hdr[w[0]] = w[1:]
    n = int(hdr["POINTS"][0])
    if n != int(hdr["WIDTH"][0]) * int(hdr["HEIGHT"][0]):
        raise ValueError("POINTS is not WIDTH x HEIGHT")
    code = "<"
    names = []
    for name, size, typ, count in zip(hdr["FIELDS"], hdr["SIZE"], hdr["TYPE"], hdr["COUNT"]):
        code += PCD_CODES[(typ, int(size))] * int(count)
        names += [name] * int(count)
    step = struct.calcsize(code)
    if len(data) - end != step * n:
        raise ValueError("the PCD data is %d bytes, want %d" % (len(data) - end, step * n))
    return names, [struct.unpack_from(code, data, end + i * step) for i in range(n)], 0


def read_input_xyz(name, path):
    """The x, y, z of the good input files (as the matrix wrote them): what the outputs are checked against."""
    pts = surface()
    if name == "halfnan.pcd":
        return [p if i % 2 else NAN for i, p in enumerate(pts)]
    if name == "one_inf.pcd":
        return [p if i != 4 else (float("inf"), 0.0, 0.0) for i, p in enumerate(pts)]
    return pts


def finite(p):
    return all(math.isfinite(v) for v in p[:3])


# ---------------------------------------------------------------------------------------------------
# Running

def digest(path):
    if not os.path.lexists(path) or not os.path.isfile(path):
        return None
    try:
        with open(path, "rb") as f:
            return hashlib.sha256(f.read()).hexdigest()
    except PermissionError:  # the unreadable input: its size, time and mode stand for its bytes
        st = os.stat(path)
        return ("unreadable", st.st_size, st.st_mtime_ns, st.st_mode)


def run(cmd, fsize=None, timeout=TIMEOUT, env_extra=None, env_drop=(), cwd=None):
    env = dict(os.environ, PCL_MULTIGPU_DEVICES="cpu", OMP_NUM_THREADS="2")
    if env_extra:
        env.update(env_extra)
    for k in env_drop:
        env.pop(k, None)

    def child():
        # SIGXFSZ at its default (kill), as a shell leaves it: the tools must ignore it themselves, so that a
        # write past the limit fails with EFBIG (as a full disk fails with ENOSPC) and is reported.
        signal.signal(signal.SIGXFSZ, signal.SIG_DFL)
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    try:
        p = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           timeout=timeout, env=env, preexec_fn=child, cwd=cwd)
        return p.returncode, p.stdout.decode(errors="replace"), p.stderr.decode(errors="replace")
    except subprocess.TimeoutExpired:
        return "timeout", "", ""


def temps_in(d):
    return {f for f in os.listdir(d) if ".tmp." in f} if d and os.path.isdir(d) else set()


class Suite:
    def __init__(self, bindir, work, pattern):
        self.bin, self.work, self.pattern = bindir, work, pattern
        self.failures, self.count = [], 0

    def tool(self, name):
        return os.path.join(self.bin, name)

    def selected(self, name):
        return self.pattern is None or self.pattern in name

    def fail(self, name, why, out="", err=""):
        self.failures.append(name)
        print("FAIL %s: %s" % (name, why))
        if err:
            print("  stderr: " + err.strip().replace("\n", "\n          "))
        if out:
            print("  stdout (tail): " + out.strip()[-400:].replace("\n", "\n          "))

    def ok(self, name, note=""):
        print("ok   %s%s" % (name, note))

    def expect_error(self, name, cmd, watch=(), fsize=None, env_extra=None, env_drop=(), outdir=None, says=(),
                     usage=False, cwd=None):
        """A case that must fail cleanly: exit 1, one stderr line starting with the tool's name and holding
        every string of `says` (and the usage when `usage`), `watch` files unchanged, no temporary left."""
        if not self.selected(name):
            return
        self.count += 1
        before = {w: digest(w) for w in watch}
        temps_before = temps_in(outdir)
        t0 = time.time()
        rc, out, err = run(cmd, fsize=fsize, env_extra=env_extra, env_drop=env_drop, cwd=cwd)
        dt = time.time() - t0
        lines = [l for l in err.split("\n") if l != ""]
        tool = os.path.basename(cmd[0])
        if rc == "timeout":
            return self.fail(name, "no answer within %d s (hang)" % TIMEOUT)
        if rc < 0:
            return self.fail(name, "killed by signal %d" % -rc, out, err)
        if rc != 1:
            return self.fail(name, "exit status %d, want 1" % rc, out, err)
        if len(lines) != 1:
            return self.fail(name, "%d lines on stderr, want exactly 1" % len(lines), out, err)
        line = lines[0]
        if not line.startswith(tool + ": "):
            return self.fail(name, "the error line does not start with '%s: '" % tool, out, err)
        for s in says:
            if s not in line:
                return self.fail(name, "the error line does not say %r" % s, out, err)
        if usage and "usage: " + tool not in line:
            return self.fail(name, "a command-line error without the usage", out, err)
        for w, h in before.items():
            if digest(w) != h:
                return self.fail(name, "%s changed" % os.path.basename(w), out, err)
        temps = temps_in(outdir) - temps_before
        if temps:
            return self.fail(name, "temporary files left: %s" % sorted(temps), out, err)
        self.ok(name, " (%.2f s): %s" % (dt, line))

    def expect_success(self, name, cmd, output=None, check=None, stdout_has=(), env_drop=(), cwd=None):
        """A case that must succeed: exit 0, nothing on stderr, and the output (when given) read back whole,
        then `check(names, rows, extra)` (returns an error text, or None)."""
        if not self.selected(name):
            return
        self.count += 1
        if output and os.path.exists(output):
            os.remove(output)
        rc, out, err = run(cmd, env_drop=env_drop, cwd=cwd)
        if rc != 0:
            return self.fail(name, "exit status %s, want 0" % rc, out, err)
        for s in stdout_has:
            if s not in out:
                return self.fail(name, "stdout does not say %r" % s, out, err)
        if output:
            if not os.path.isfile(output):
                return self.fail(name, "no output written", out, err)
            try:
                names, rows, extra = read_cloud(output)
            except (ValueError, KeyError, IndexError, struct.error) as e:
                return self.fail(name, "the output does not read back: %s" % e, out, err)
            if check:
                why = check(names, rows, extra)
                if why:
                    return self.fail(name, why, out, err)
            temps = temps_in(os.path.dirname(output))
            if temps:
                return self.fail(name, "temporary files left: %s" % sorted(temps), out, err)
        self.ok(name)


# ---------------------------------------------------------------------------------------------------
# What a right output is

def xyz_of(names, rows):
    ix, iy, iz = names.index("x"), names.index("y"), names.index("z")
    return [(r[ix], r[iy], r[iz]) for r in rows]


def same_points(a, b, tol):
    """None when a and b are the same points (NaN where NaN), else what differs."""
    if len(a) != len(b):
        return "%d points, want %d" % (len(a), len(b))
    for i, (p, q) in enumerate(zip(a, b)):
        if finite(p) != finite(q):
            return "point %d is %s, want %s" % (i, p, q)
        if finite(p) and max(abs(u - v) for u, v in zip(p, q)) > tol:
            return "point %d is %s, want %s (tolerance %g)" % (i, p, q, tol)
    return None


def check_normals(inp):
    def check(names, rows, _):
        for f in ("x", "y", "z", "normal_x", "normal_y", "normal_z", "curvature"):
            if f not in names:
                return "no field %s in the output" % f
        why = same_points(xyz_of(names, rows), inp, 1e-6)
        if why:
            return why
        inx = names.index("normal_x")
        for i, r in enumerate(rows):
            if not finite(inp[i]):
                continue
            n = r[inx:inx + 3]
            if not abs(math.sqrt(sum(v * v for v in n)) - 1.0) < 1e-3:
                return "normal %d is %s, not of unit length" % (i, n)
            if abs(n[2]) < 0.6:  # the surface is a gentle wave over the xy plane
                return "normal %d is %s, far from the surface's" % (i, n)
        return None
    return check


def check_smooth(inp, fields):
    def check(names, rows, _):
        if names != fields:
            return "fields %s, want the input's %s" % (names, fields)
        why = same_points(xyz_of(names, rows), inp, 0.2)  # moved a little, NaN kept
        if why:
            return why
        if sum(1 for p, q in zip(xyz_of(names, rows), inp) if finite(q) and p != q) == 0:
            return "no point moved"
        return None
    return check


def check_icp(want):
    def check(names, rows, _):
        return same_points(xyz_of(names, rows), want, 2e-3)
    return check


def check_geodesic(a, b):
    def check(names, rows, edges):
        pts = xyz_of(names, rows)
        if len(pts) < 2 or edges != len(pts) - 1:
            return "%d points and %d edges: not a polyline" % (len(pts), edges)
        for end, want in (("start", a), ("end", b)):
            p = pts[0] if end == "start" else pts[-1]
            if max(abs(u - v) for u, v in zip(p, want)) > 1e-5:
                return "the path's %s is %s, want %s" % (end, p, want)
        return None
    return check


def check_segment(inp):
    def check(names, rows, _):
        if "label" not in names:
            return "no label field"
        why = same_points(xyz_of(names, rows), inp, 1e-6)
        if why:
            return why
        il = names.index("label")
        for i, r in enumerate(rows):
            if not finite(inp[i]) and r[il] != 4294967295:
                return "the NaN point %d has label %d, want 4294967295" % (i, r[il])
            if finite(inp[i]) and r[il] == 4294967295:  # the surface is one connected piece
                return "the point %d of the connected surface is left out (label 4294967295)" % i
        return None
    return check


# ---------------------------------------------------------------------------------------------------
# The matrix

def tool_cmd(s, tool, inp, out, good):
    """The command line of `tool` on input `inp` (output `out`; `good` a good second cloud for ICP)."""
    t = s.tool(tool)
    return {
        "pcl_mg_knn": [t, inp, "-k", "4"],
        "pcl_mg_normals": [t, inp, out, "-k", "8"],
        "pcl_mg_smooth": [t, inp, out, "-k", "10", "-iterations", "2"],
        "pcl_mg_icp": [t, inp, good, out, "-i", "5", "-d", "0.2"],
        "pcl_mg_geodesic": [t, inp, out, "-from", "1", "-to", "889"],
        "pcl_mg_segment": [t, inp, out, "-reps", "8"],
    }[tool]


def with_flags(cmd, extra, replace=True):
    """cmd with the flags of `extra` added; with `replace`, a flag cmd already gives (with its value) is taken
    out first, so that the value under test is the only one."""
    cmd = list(cmd)
    if replace:
        for a in extra:
            if a.startswith("-") and a in cmd[1:]:
                i = cmd.index(a, 1)
                del cmd[i:i + 2]
    return cmd + extra


def out_ext(tool):
    return ".ply" if tool in ("pcl_mg_geodesic", "pcl_mg_segment") else ".pcd"


def main():
    args = sys.argv[1:]
    pattern = None
    if "-k" in args:
        i = args.index("-k")
        pattern = args[i + 1]
        del args[i:i + 2]
    if not args:
        print(__doc__)
        return 2
    bindir = os.path.abspath(args[0])
    for t in TOOLS:
        if not os.access(os.path.join(bindir, t), os.X_OK):
            print("FAIL: no tool %s in %s" % (t, bindir))
            return 1
    work = os.path.abspath(args[1]) if len(args) > 1 else tempfile.mkdtemp(prefix="tool_matrix_")
    if os.path.exists(work):
        for root, dirs, _ in os.walk(work):
            for d in dirs:
                os.chmod(os.path.join(root, d), 0o755)
        shutil.rmtree(work)
    os.makedirs(work)
    s = Suite(bindir, work, pattern)
    indir = os.path.join(work, "in")
    os.makedirs(indir)
    good, bad = make_files(indir)
    outdir = os.path.join(work, "out")
    os.makedirs(outdir)
    ref = good["binary.pcd"]
    pts = surface()
    earlier = b"an earlier output that a failed run must leave as it is\n"

    def fresh_out(tool, tag, folder=outdir):
        p = os.path.join(folder, tag.replace("/", "_") + out_ext(tool))
        with open(p, "wb") as f:
            f.write(earlier)
        return p

    # 1. Every tool on every bad input (ICP also with the bad file as its target). The line names the file.
    for tool in TOOLS:
        for name, path in sorted(bad.items()):
            o = fresh_out(tool, "%s_%s" % (tool, name))
            s.expect_error("%s/input/%s" % (tool, name), tool_cmd(s, tool, path, o, ref), watch=[path, o], outdir=outdir,
                           says=[path])
        if tool == "pcl_mg_icp":
            for name, path in sorted(bad.items()):
                o = fresh_out(tool, "target_%s" % name)
                s.expect_error("pcl_mg_icp/target/%s" % name, [s.tool(tool), ref, path, o, "-d", "0.2"], watch=[path, o],
                               outdir=outdir, says=[path])
        # Without PCL_MULTIGPU_DEVICES the default pool may say where it runs: not on stderr, which holds the
        # error's one line.
        o = fresh_out(tool, "%s_env_unset" % tool)
        s.expect_error("%s/input/empty.pcd_devices_unset" % tool, tool_cmd(s, tool, bad["empty.pcd"], o, ref),
                       watch=[o], outdir=outdir, env_drop=("PCL_MULTIGPU_DEVICES",), says=[bad["empty.pcd"]])

    # 2. Bad flags. Each tool: bad -k values, an unknown flag, device specs it cannot satisfy; then its own.
    # (tag, flags, what the line must name); the flags replace the tool's own values of the same flags.
    common = [("k0", ["-k", "0"], ["-k", "'0'"]), ("k-5", ["-k", "-5"], ["-k", "'-5'"]),
              ("k1e9", ["-k", "1e9"], ["-k", "'1e9'"]), ("kabc", ["-k", "abc"], ["-k", "'abc'"]),
              ("k5x", ["-k", "5x"], ["-k", "'5x'"]), ("k0x10", ["-k", "0x10"], ["-k", "'0x10'"]),
              ("k_space", ["-k", " 5"], ["-k"]), ("k_float", ["-k", "4.5"], ["-k", "'4.5'"]),
              ("k_empty", ["-k", ""], ["-k"]), ("k_huge", ["-k", "99999999999999999999"], ["-k", "out of range"]),
              ("k_missing", ["-k"], ["-k", "wants a value"]), ("k_twice", ["-k", "5", "-k", "6"], ["-k", "twice"]),
              ("unknown_flag", ["--frobnicate"], ["'--frobnicate'"]), ("unknown_short", ["-q"], ["'-q'"]),
              ("devices_bogus", ["--devices", "bogus"], ["--devices", "bogus"]),
              ("devices_cpu0", ["--devices", "cpu:0"], ["--devices", "cpu:0"]),
              ("devices_cpu_huge", ["--devices", "cpu:99999"], ["--devices", "cpu:99999"]),
              ("devices_gpu99", ["--devices", "cuda:99"], ["--devices", "cuda:99"]),
              ("devices_empty", ["--devices", ""], ["--devices"]),
              ("extra_positional", ["stray_argument"], ["'stray_argument'"])]
    per_tool = {
        "pcl_mg_knn": [("r0", ["-r", "0"], ["-r"]), ("r-1", ["-r", "-1"], ["-r"]), ("rnan", ["-r", "nan"], ["-r"]),
                       ("rinf", ["-r", "inf"], ["-r"]), ("r1e999", ["-r", "1e999"], ["-r"]),
                       ("r1e300", ["-r", "1e300"], ["-r", "'1e300'"]),
                       ("demo0", ["--demo", "0"], ["--demo"]), ("demo_abc", ["--demo", "abc"], ["--demo"])],
        "pcl_mg_normals": [("radius0", ["-radius", "0"], ["-radius"]), ("radius_abc", ["-radius", "abc"], ["-radius"]),
                           ("ko0", ["-ko", "0", "--orient"], ["-ko"]), ("ko_no_orient", ["-ko", "5"], ["-ko"]),
                           ("viewpoint2", ["--viewpoint", "1,2"], ["--viewpoint"]),
                           ("viewpoint_abc", ["--viewpoint", "1,b,3"], ["--viewpoint"]),
                           ("viewpoint_inf", ["--viewpoint", "1,inf,3"], ["--viewpoint"]),
                           ("k65537", ["-k", "65537"], ["-k"])],
        "pcl_mg_smooth": [("alpha0", ["-alpha", "0"], ["-alpha"]), ("alpha2", ["-alpha", "2"], ["-alpha"]),
                          ("iterations-1", ["-iterations", "-1"], ["-iterations", "'-1'"]),
                          ("iterations_abc", ["-iterations", "abc"], ["-iterations"]),
                          ("sigma-1", ["-sigma", "-1"], ["-sigma"]), ("sigma_nan", ["-sigma", "nan"], ["-sigma"]),
                          ("sigma1e300", ["-sigma", "1e300"], ["-sigma", "'1e300'"]),
                          ("lambda_abc", ["-lambda", "abc"], ["-lambda"]), ("mu_nan", ["-mu", "nan"], ["-mu"]),
                          ("mu_huge", ["-mu", "1e39"], ["-mu"]), ("k128", ["-k", "128"], ["-k", "'128'"]),
                          ("noise_no_demo", ["--noise", "0.1"], ["--noise"])],
        "pcl_mg_icp": [("i-1", ["-i", "-1"], ["-i", "'-1'"]), ("i_abc", ["-i", "abc"], ["-i"]), ("d0", ["-d", "0"], ["-d", "'0'"]),
                       ("d-1", ["-d", "-1"], ["-d"]), ("dabc", ["-d", "abc"], ["-d", "'abc'"]), ("dinf", ["-d", "inf"], ["-d"]),
                       ("d1e300", ["-d", "1e300"], ["-d", "'1e300'"]),
                       ("init3", ["--init", "1,2,3"], ["--init"]), ("init_abc", ["--init", "1,2,3,4,5,x"], ["--init"]),
                       ("both_modes", ["--reciprocal", "--bidirectional"], ["--reciprocal", "--bidirectional"])],
        "pcl_mg_geodesic": [("from_abc", ["-from", "abc"], ["-from", "'abc'"]),
                            ("from_huge", ["-from", "99999999"], ["-from", "'99999999'"]),
                            ("from_neg", ["-from", "-1"], ["-from", "'-1'"]), ("to_900", ["-to", "900"], ["-to", "'900'"]),
                            ("alpha2", ["-alpha", "2"], ["-alpha"]), ("from_xy", ["-from", "1,2"], ["-from"]),
                            ("k0", ["-k", "0"], ["-k"])],
        "pcl_mg_segment": [("rule_foo", ["-rule", "foo"], ["-rule", "'foo'"]), ("refine2", ["-refine", "2"], ["-refine"]),
                           ("jump1", ["-jump", "1"], ["-jump"]), ("levels0", ["-levels", "0"], ["-levels"]),
                           ("threshold2", ["-threshold", "2"], ["-threshold"]), ("reps0", ["-reps", "0"], ["-reps", "'0'"]),
                           ("reps_abc", ["-reps", "abc"], ["-reps", "'abc'"]), ("k2", ["-k", "2"], ["-k", "'2'"])],
    }
    # ICP has no -k: its -i takes the same bad values (-i 0 is right there: no iteration).
    icp_common = [(t.replace("k", "i", 1), [{"-k": "-i"}.get(a, a) for a in e], [{"-k": "-i"}.get(a, a) for a in w])
                  for t, e, w in common if t.startswith("k") and t != "k0"] + [c for c in common if not c[0].startswith("k")]
    for tool in TOOLS:
        for tag, extra, says in (icp_common if tool == "pcl_mg_icp" else common) + per_tool[tool]:
            o = fresh_out(tool, "%s_flag_%s" % (tool, tag))
            cmd = with_flags(tool_cmd(s, tool, ref, o, ref), extra)
            s.expect_error("%s/flag/%s" % (tool, tag), cmd, watch=[ref, o], outdir=outdir, says=says, usage=True)
        o = fresh_out(tool, "%s_env" % tool)
        s.expect_error("%s/flag/env_devices_bogus" % tool, tool_cmd(s, tool, ref, o, ref), watch=[ref, o],
                       env_extra={"PCL_MULTIGPU_DEVICES": "cuda:zz"}, outdir=outdir, says=["PCL_MULTIGPU_DEVICES"], usage=True)
        s.expect_error("%s/flag/no_arguments" % tool, [s.tool(tool)], says=["no input"], usage=True)
        # The flag errors come before the input is read: a bad flag with a bad file names the flag.
        o = fresh_out(tool, "%s_flag_and_file" % tool)
        s.expect_error("%s/flag/bad_flag_bad_file" % tool, tool_cmd(s, tool, bad["empty.pcd"], o, ref) + ["--frobnicate"],
                       watch=[o], outdir=outdir, says=["--frobnicate"], usage=True)

    # 2b. The values that are right are the ones read (not a default): a -k the tool reports, a negative
    # value after its flag, "--" before a file whose name starts with '-'.
    dash = os.path.join(indir, "-dash.pcd")
    shutil.copy(ref, dash)
    s.expect_success("pcl_mg_knn/flag/k7_read", [s.tool("pcl_mg_knn"), ref, "-k", "7"], stdout_has=["kNN k=7:", "900 of 900"])
    s.expect_success("pcl_mg_knn/flag/k_plus", [s.tool("pcl_mg_knn"), ref, "-k", "+3"], stdout_has=["kNN k=3:"])
    s.expect_success("pcl_mg_knn/flag/radius_only", [s.tool("pcl_mg_knn"), ref, "-r", "0.1"], stdout_has=["Radius search r=0.1:"])
    s.expect_success("pcl_mg_knn/flag/double_dash", [s.tool("pcl_mg_knn"), "-k", "2", "--", "-dash.pcd"], stdout_has=["kNN k=2:"],
                     cwd=indir)
    s.expect_error("pcl_mg_knn/flag/dash_file_without_double_dash", [s.tool("pcl_mg_knn"), "-dash.pcd"], says=["'-dash.pcd'"],
                   usage=True, cwd=indir)
    o = os.path.join(outdir, "smooth_sigma_inf.pcd")
    s.expect_success("pcl_mg_smooth/flag/sigma_inf", [s.tool("pcl_mg_smooth"), ref, o, "-iterations", "1", "-sigma", "inf"], output=o,
                     check=check_smooth(pts, ["x", "y", "z"]), stdout_has=["sigma inf"])
    o = os.path.join(outdir, "smooth_negative_mu.pcd")
    s.expect_success("pcl_mg_smooth/flag/negative_value", [s.tool("pcl_mg_smooth"), ref, o, "-iterations", "1", "-mu", "-0.5",
                                                          "-lambda", "0.4"], output=o, check=check_smooth(pts, ["x", "y", "z"]))

    # 3. Outputs that cannot be written, and writes that fail part way (RLIMIT_FSIZE in the child).
    afile = os.path.join(outdir, "a_file.pcd")
    with open(afile, "wb") as f:
        f.write(earlier)
    os.mkdir(os.path.join(outdir, "a_directory.pcd"))
    os.mkdir(os.path.join(outdir, "a_directory.ply"))
    os.mkfifo(os.path.join(outdir, "a_fifo.pcd"))
    os.mkfifo(os.path.join(outdir, "a_fifo.ply"))
    for tool in TOOLS[1:]:
        ext = out_ext(tool)
        outputs = [("missing_folder", os.path.join(work, "no_such_folder", "out" + ext)),
                   ("output_is_directory", os.path.join(outdir, "a_directory" + ext)),
                   ("output_is_fifo", os.path.join(outdir, "a_fifo" + ext)),
                   ("parent_is_file", os.path.join(afile, "out" + ext)),
                   ("wrong_extension", os.path.join(outdir, "out.txt")),
                   ("name_too_long", os.path.join(outdir, "n" * 300 + ext))]
        if os.path.isdir("/proc/self"):  # a folder no one, root included, can create a file in
            outputs.append(("proc_folder", "/proc/self/out" + ext))
        for tag, o in outputs:
            s.expect_error("%s/output/%s" % (tool, tag), tool_cmd(s, tool, ref, o, ref), watch=[ref, afile], outdir=outdir,
                           says=[o if len(o) < 200 else "cannot write"])
        if os.geteuid() != 0:  # root writes into a read-only folder, and over a read-only file, anyway
            ro = os.path.join(work, "readonly")
            os.makedirs(ro, exist_ok=True)
            os.chmod(ro, 0o555)
            o = os.path.join(ro, "out" + ext)
            s.expect_error("%s/output/readonly_folder" % tool, tool_cmd(s, tool, ref, o, ref), watch=[ref], outdir=ro, says=[o])
            o = fresh_out(tool, "%s_readonly_file" % tool)
            os.chmod(o, 0o444)
            s.expect_error("%s/output/readonly_file" % tool, tool_cmd(s, tool, ref, o, ref), watch=[ref, o], outdir=outdir, says=[o])
        # The size of a whole output, for limits that cut the write in its header and in its data.
        probe = os.path.join(outdir, "%s_probe%s" % (tool, ext))
        rc, out, err = run(tool_cmd(s, tool, ref, probe, ref))
        size = os.path.getsize(probe) if rc == 0 and os.path.isfile(probe) else 4096
        for limit in (100, size // 2, size - 1):
            o = fresh_out(tool, "%s_fsize_%d" % (tool, limit))
            s.expect_error("%s/write/rlimit_fsize_%d_of_%d" % (tool, limit, size), tool_cmd(s, tool, ref, o, ref), watch=[ref, o],
                           fsize=limit, outdir=outdir, says=[o, "too large"])
        # Output = input, and the write fails: the input survives.
        same = os.path.join(outdir, "%s_same%s" % (tool, ext))
        shutil.copy(ref if ext == ".pcd" else good["binary.ply"], same)
        cmd = tool_cmd(s, tool, same, same, ref)
        for limit in (100, size // 2):
            s.expect_error("%s/write/output_is_input_fsize_%d" % (tool, limit), cmd, watch=[same], fsize=limit, outdir=outdir,
                           says=[same])
        # Output = input, and the run goes through: the output replaces the input, whole and right.
        checks = {"pcl_mg_normals": check_normals(pts), "pcl_mg_smooth": check_smooth(pts, ["x", "y", "z"]),
                  "pcl_mg_icp": None, "pcl_mg_geodesic": check_geodesic(pts[1], pts[889]), "pcl_mg_segment": check_segment(pts)}
        s.expect_success("%s/write/output_is_input" % tool, cmd, output=None)
        if s.selected("%s/write/output_is_input" % tool):
            s.count += 1
            try:
                names, rows, extra = read_cloud(same)
                why = checks[tool](names, rows, extra) if checks[tool] else None
            except (ValueError, KeyError, IndexError, struct.error) as e:
                why = "the replaced input does not read back: %s" % e
            if why:
                s.fail("%s/write/output_is_input_right" % tool, why)
            else:
                s.ok("%s/write/output_is_input_right" % tool)
        # An earlier output replaced by a good run keeps its permissions; through a symbolic link, the file it
        # points at is replaced and the link stays.
        o = fresh_out(tool, "%s_mode" % tool)
        os.chmod(o, 0o640)
        link = os.path.join(outdir, "%s_link%s" % (tool, ext))
        os.symlink(os.path.basename(o), link)
        name = "%s/write/keeps_mode_and_link" % tool
        if s.selected(name):
            s.count += 1
            rc, out, err = run(tool_cmd(s, tool, ref, link, ref))
            mode = os.stat(o).st_mode & 0o777
            if rc != 0:
                s.fail(name, "exit status %s, want 0" % rc, out, err)
            elif not os.path.islink(link) or mode != 0o640 or digest(o) == hashlib.sha256(earlier).hexdigest():
                s.fail(name, "link %s, mode %o, replaced %s" % (os.path.islink(link), mode, digest(o) != hashlib.sha256(earlier).hexdigest()))
            else:
                s.ok(name)

    # Two runs at once onto one output: both go through, and the output is one of them, whole.
    name = "pcl_mg_normals/write/two_at_once"
    if s.selected(name):
        s.count += 1
        o = fresh_out("pcl_mg_normals", "two_at_once")
        env = dict(os.environ, PCL_MULTIGPU_DEVICES="cpu", OMP_NUM_THREADS="1")
        ps = [subprocess.Popen([s.tool("pcl_mg_normals"), "--demo", "20000", o, "-k", k], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, env=env) for k in ("6", "9")]
        rcs = [p.wait(timeout=TIMEOUT) for p in ps]
        try:
            names, rows, _ = read_cloud(o)
            why = None if len(rows) == 20000 and "normal_x" in names else "%d points" % len(rows)
        except (ValueError, KeyError, IndexError, struct.error) as e:
            why = str(e)
        if rcs != [0, 0] or why or temps_in(outdir):
            s.fail(name, "exit %s, output: %s, temporaries %s" % (rcs, why, sorted(temps_in(outdir))))
        else:
            s.ok(name)

    # 4. ICP without enough points for a pose: 1 or 2 points, identical points, far apart clouds.
    few = {
        "one_point.pcd": (pcd_ascii([(0.1, 0.2, 0.3)]), ["1 point"]),
        "two_points.pcd": (pcd_ascii([(0.1, 0.2, 0.3), (0.4, 0.5, 0.6)]), ["2 points"]),
        "identical.pcd": (pcd_ascii([(0.1, 0.2, 0.3)] * 40), ["fewer than 3 distinct"]),
        "two_distinct.pcd": (pcd_ascii([(0.1, 0.2, 0.3)] * 20 + [(0.5, 0.5, 0.5)] * 20), ["fewer than 3 distinct"]),
        "two_and_nan.pcd": (pcd_ascii([(0.1, 0.2, 0.3), NAN, NAN, (0.4, 0.5, 0.6)]), ["2 points"]),
        "far.pcd": (pcd_ascii([(x + 100.0, y, z) for x, y, z in pts]), ["fewer than 3 correspondences", "-d 0.05"]),
        "two_near.pcd": (pcd_ascii([pts[0], pts[1]] + [(x + 100.0, y, z) for x, y, z in pts[2:]]),
                         ["fewer than 3 correspondences"]),
    }
    for name, (data, says) in few.items():
        p = os.path.join(indir, name)
        with open(p, "wb") as f:
            f.write(data)
        for role in ("source", "target"):
            o = fresh_out("pcl_mg_icp", "icp_%s_%s" % (role, name))
            cmd = [s.tool("pcl_mg_icp"), p, ref, o] if role == "source" else [s.tool("pcl_mg_icp"), ref, p, o]
            for mode in ([], ["--reciprocal"], ["--bidirectional"], ["--plane"]):
                if mode and not name.startswith(("far", "two_near")):
                    continue
                s.expect_error("pcl_mg_icp/degenerate/%s_%s%s" % (role, name, "".join(mode).replace("--", "_")),
                               cmd + ["-d", "0.05"] + mode, watch=[p, o, ref], outdir=outdir, says=says + [p])

    # 5. Interrupted runs: SIGINT / SIGTERM while the output is being written (caught by watching for the
    # temporary file) and while the run still computes. The tool dies of the signal, the earlier output is
    # left as it was, and no temporary is left.
    sigdir = os.path.join(work, "signal")
    os.makedirs(sigdir)
    env = dict(os.environ, PCL_MULTIGPU_DEVICES="cpu")
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        for when in ("writing", "computing"):
            name = "pcl_mg_normals/signal/%s_while_%s" % (signal.Signals(sig).name, when)
            if not s.selected(name):
                continue
            s.count += 1
            o = fresh_out("pcl_mg_normals", "signal", folder=sigdir)
            caught = False
            for attempt in range(5):
                p = subprocess.Popen([s.tool("pcl_mg_normals"), "--demo", "400000", o, "-k", "6"], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, env=env)
                if when == "computing":
                    time.sleep(0.3)
                    caught = p.poll() is None
                else:
                    while p.poll() is None:
                        if temps_in(sigdir):
                            caught = True
                            break
                if caught:
                    p.send_signal(sig)
                try:
                    p.wait(timeout=TIMEOUT)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
                    caught = None
                    break
                if caught:
                    break
                with open(o, "wb") as f:  # the run went through before the signal: again
                    f.write(earlier)
            with open(o, "rb") as f:
                now = f.read()
            if caught is None:
                s.fail(name, "did not end after the signal")
            elif not caught:
                s.fail(name, "the run was never caught %s in 5 tries" % when)
            elif p.returncode != -sig:
                s.fail(name, "exit status %s, want death by signal %d" % (p.returncode, sig))
            elif now != earlier:
                s.fail(name, "the earlier output changed")
            elif temps_in(sigdir):
                s.fail(name, "temporary files left: %s" % sorted(temps_in(sigdir)))
            else:
                s.ok(name, " (attempt %d)" % (attempt + 1))

    # 6. Good cases: every tool on every good format, exit 0, an output that reads back and is right.
    for tool in TOOLS:
        for name, path in sorted(good.items()):
            inp = read_input_xyz(name, path)
            o = os.path.join(outdir, "good_%s_%s%s" % (tool, name.replace(".", "_"), out_ext(tool)))
            cmd = tool_cmd(s, tool, path, o, ref)
            check, stdout_has = None, ()
            if tool == "pcl_mg_knn":
                nf = sum(1 for p in inp if finite(p))
                stdout_has = ["kNN k=4: %d of %d points with all k found" % (nf, len(inp))]
            elif tool == "pcl_mg_normals":
                check = check_normals(inp)
            elif tool == "pcl_mg_smooth":
                fields = ["x", "y", "z"]
                if name == "normals.xyz":
                    fields = ["x", "y", "z", "normal_x", "normal_y", "normal_z", "curvature"]
                elif name == "rgb.pcd":
                    fields = ["x", "y", "z", "rgb", "intensity"]
                check = check_smooth(inp, fields)
            elif tool == "pcl_mg_icp":
                # The file, moved by a known pose, registered back onto it: the aligned points are the file's.
                mv = os.path.join(indir, "moved_%s.pcd" % name.replace(".", "_"))
                with open(mv, "wb") as f:
                    f.write(pcd_ascii([moved([p])[0] if finite(p) else NAN for p in inp]))
                cmd = [s.tool(tool), mv, path, o, "-i", "60", "-d", "0.2"]
                check = check_icp([p for p in inp if finite(p)])
            elif tool == "pcl_mg_geodesic":
                check = check_geodesic(inp[1], inp[889])
            elif tool == "pcl_mg_segment":
                check = check_segment(inp)
            s.expect_success("%s/good/%s" % (tool, name), cmd, output=None if tool == "pcl_mg_knn" else o, check=check,
                             stdout_has=stdout_has)
        name = "%s/help" % tool
        if s.selected(name):
            s.count += 1
            rc, out, err = run([s.tool(tool), "-h"])
            if rc != 0 or "Usage" not in out or "Input formats" not in out or err.strip():
                s.fail(name, "-h: exit %s, want 0 with the usage and the formats on stdout, nothing on stderr" % rc, out, err)
            else:
                s.ok(name)
    # Runs without PCL_MULTIGPU_DEVICES: nothing on stderr either.
    o = os.path.join(outdir, "normals_default_pool.pcd")
    s.expect_success("pcl_mg_normals/good/devices_unset", [s.tool("pcl_mg_normals"), ref, o], output=o, check=check_normals(pts),
                     env_drop=("PCL_MULTIGPU_DEVICES",))
    # More good flags: ICP with -i 0 and the modes, geodesic endpoints as coordinates, segment's rules.
    mv = os.path.join(indir, "moved_binary_pcd.pcd")
    for tag, extra, chk in (("i0", ["-i", "0"], None), ("reciprocal", ["--reciprocal"], check_icp(pts)),
                            ("bidirectional", ["--bidirectional"], check_icp(pts)), ("plane", ["--plane"], check_icp(pts))):
        o = os.path.join(outdir, "icp_%s.pcd" % tag)
        s.expect_success("pcl_mg_icp/good/%s" % tag, with_flags([s.tool("pcl_mg_icp"), mv, ref, o, "-i", "60", "-d", "0.2"], extra),
                         output=o, check=chk)
    o = os.path.join(outdir, "geodesic_xyz.ply")
    a, b = pts[1], pts[889]
    s.expect_success("pcl_mg_geodesic/good/coordinates",
                     [s.tool("pcl_mg_geodesic"), ref, o, "-from", "%r,%r,%r" % a, "-to", "%.4f,%.4f,%.4f" % b], output=o,
                     check=check_geodesic(a, b))
    o = os.path.join(outdir, "geodesic_nan.ply")
    s.expect_error("pcl_mg_geodesic/flag/from_nan_point", [s.tool("pcl_mg_geodesic"), good["halfnan.pcd"], o, "-from", "2", "-to", "889"],
                   says=["-from", "not finite"], usage=True)
    for rule in ("first", "last"):
        o = os.path.join(outdir, "segment_%s.ply" % rule)
        s.expect_success("pcl_mg_segment/good/rule_%s" % rule, [s.tool("pcl_mg_segment"), ref, o, "-reps", "8", "-rule", rule],
                         output=o, check=check_segment(pts))
    # Demo runs (no input file) of the tools that write.
    for tool, n in (("pcl_mg_normals", "2000"), ("pcl_mg_smooth", "2000"), ("pcl_mg_icp", "2000"),
                    ("pcl_mg_geodesic", "2000"), ("pcl_mg_segment", "3000")):
        o = os.path.join(outdir, "demo_%s%s" % (tool, out_ext(tool)))
        extra = ["-iterations", "3"] if tool == "pcl_mg_smooth" else []
        s.expect_success("%s/good/demo" % tool, [s.tool(tool), "--demo", n, o] + extra, output=o)
    # The smoothed cloud keeps the input's fields, in PLY too.
    o = os.path.join(outdir, "normals_then_smooth.ply")
    s.expect_success("pcl_mg_smooth/good/keeps_fields_ply", [s.tool("pcl_mg_smooth"), good["normals.xyz"], o, "-iterations", "2"],
                     output=o, check=check_smooth(pts, ["x", "y", "z", "normal_x", "normal_y", "normal_z", "curvature"]))

    print("\n%d cases, %d passed, %d failed" % (s.count, s.count - len(s.failures), len(s.failures)))
    if s.failures:
        print("failed: " + " ".join(s.failures))
        return 1
    for root, dirs, _ in os.walk(work):
        for d in dirs:
            os.chmod(os.path.join(root, d), 0o755)
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
