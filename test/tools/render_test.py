#!/usr/bin/env python3
"""pcl_mg_render against small generated clouds (issue 30): the PNG it writes is decoded here and checked.

Each case renders a few thousand points and checks the image: its width and height as asked, not blank (enough
pixels off the background, enough distinct colours), the whole cloud in the picture (nothing drawn on the
image's border), and the colours that must be there: the two labels' (PCL's Glasbey palette: label 0 green,
label 1 red), the two faces' normal colours, the second cloud's colour beside the first's, the path's colour.
Then the bad cases: a missing input and an unknown flag end with exit status 1 and one line on stderr, a failed
render leaves an earlier output as it was, and without a display and without xvfb-run the tool says so in
one line.

  render_test.py BIN_DIR [WORK_DIR]

Exit status 77 (ctest's SKIP_RETURN_CODE) when the renderer cannot run here: pcl_mg_render was not built
(PCL without its visualization component), or there is no X display and no xvfb-run (scripts/setup-deps
--render installs it). Standard library only: the PNG is decoded with zlib and struct.
"""
import math
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import zlib

SKIP = 77
TIMEOUT = 120


# ---------------------------------------------------------------------------------------------------
# PNG

def read_png(path):
    """(width, height, rows) of an 8-bit RGB or RGBA PNG, rows a list of lists of (r, g, b)."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("%s: not a PNG" % path)
    pos, idat, ihdr = 8, [], None
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        if zlib.crc32(kind + body) & 0xffffffff != struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])[0]:
            raise ValueError("%s: bad CRC in chunk %r" % (path, kind))
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + n
    w, h, depth, ctype, _, _, interlace = ihdr
    if depth != 8 or ctype not in (2, 6) or interlace != 0:
        raise ValueError("%s: want an 8-bit RGB(A) PNG, not interlaced (depth %d, colour type %d)" % (path, depth, ctype))
    bpp = 3 if ctype == 2 else 4
    raw = zlib.decompress(b"".join(idat))
    stride = w * bpp
    rows, prev, p = [], bytearray(stride), 0
    for _ in range(h):
        filt = raw[p]
        line = bytearray(raw[p + 1:p + 1 + stride])
        p += 1 + stride
        for i in range(stride):
            a = line[i - bpp] if i >= bpp else 0
            b = prev[i]
            c = prev[i - bpp] if i >= bpp else 0
            if filt == 1:
                line[i] = (line[i] + a) & 255
            elif filt == 2:
                line[i] = (line[i] + b) & 255
            elif filt == 3:
                line[i] = (line[i] + (a + b) // 2) & 255
            elif filt == 4:
                pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                line[i] = (line[i] + pred) & 255
            elif filt != 0:
                raise ValueError("%s: unknown PNG filter %d" % (path, filt))
        rows.append([tuple(line[i:i + 3]) for i in range(0, stride, bpp)])
        prev = line
    return w, h, rows


# ---------------------------------------------------------------------------------------------------
# Clouds

def write_pcd(path, fields, types, pts):
    """An ASCII PCD: fields names, types ('F' or 'U'), pts tuples."""
    n = len(pts)
    with open(path, "w") as f:
        f.write("# .PCD v0.7\nVERSION 0.7\nFIELDS %s\nSIZE %s\nTYPE %s\nCOUNT %s\nWIDTH %d\nHEIGHT 1\n"
                "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS %d\nDATA ascii\n"
                % (" ".join(fields), " ".join(["4"] * len(fields)), " ".join(types), " ".join(["1"] * len(fields)), n, n))
        for p in pts:
            f.write(" ".join(str(v) if t == "U" else "%.6f" % v for v, t in zip(p, types)) + "\n")


def grid(nx, ny, x0, x1, y0, y1, z=0.0):
    return [(x0 + (x1 - x0) * i / (nx - 1), y0 + (y1 - y0) * j / (ny - 1), z) for i in range(nx) for j in range(ny)]


def make_files(work):
    files = {}
    # Two labels: the left half 0, the right half 1 (3000 points on the plane z = 0).
    pts = grid(60, 50, -1.0, 1.0, -0.8, 0.8)
    files["labels"] = os.path.join(work, "labels.pcd")
    write_pcd(files["labels"], ["x", "y", "z", "label"], ["F", "F", "F", "U"], [p + (0 if p[0] < 0 else 1,) for p in pts])
    # A scalar field: value = x.
    files["field"] = os.path.join(work, "field.pcd")
    write_pcd(files["field"], ["x", "y", "z", "value"], ["F", "F", "F", "F"], [p + (p[0],) for p in pts])
    # Normals: a floor (z = 0, normal +z) and a wall (x = 0.3, normal +x), both facing the default view.
    floor = [(x, y, 0.0, 0.0, 0.0, 1.0) for x, y, _ in grid(40, 40, -1.0, 0.2, -0.6, 0.6)]
    wall = [(0.3, y, z, 1.0, 0.0, 0.0) for y, z, _ in grid(40, 40, -0.6, 0.6, 0.05, 1.0)]
    files["normals"] = os.path.join(work, "normals.pcd")
    write_pcd(files["normals"], ["x", "y", "z", "normal_x", "normal_y", "normal_z"], ["F"] * 6, floor + wall)
    # A second cloud above the first, smaller (as a source above its target).
    files["second"] = os.path.join(work, "second.pcd")
    write_pcd(files["second"], ["x", "y", "z"], ["F"] * 3, grid(40, 30, -0.5, 0.9, -0.5, 0.5, 0.4))
    # A path across the plane, on it, from corner to corner (an ASCII PLY of vertices, as pcl_mg_geodesic's).
    path = [(-0.9 + 1.8 * t / 99, -0.7 + 1.4 * t / 99, 0.0) for t in range(100)]
    files["path"] = os.path.join(work, "path.ply")
    with open(files["path"], "w") as f:
        f.write("ply\nformat ascii 1.0\nelement vertex %d\nproperty float x\nproperty float y\nproperty float z\n"
                "element edge %d\nproperty int vertex1\nproperty int vertex2\nend_header\n" % (len(path), len(path) - 1))
        for p in path:
            f.write("%.6f %.6f %.6f\n" % p)
        for i in range(len(path) - 1):
            f.write("%d %d\n" % (i, i + 1))
    return files


# ---------------------------------------------------------------------------------------------------
# Checks

failures = []


def fail(case, msg):
    failures.append("%s: %s" % (case, msg))
    print("FAIL %s: %s" % (case, msg))


def near(a, b, tol):
    return all(abs(x - y) <= tol for x, y in zip(a, b))


def check_image(case, png, size, bg, colours, tol=6, min_share=0.005, min_distinct=2):
    """The PNG's size, not blank, the whole cloud inside it, each of colours covering min_share of it."""
    try:
        w, h, rows = read_png(png)
    except (OSError, ValueError) as e:
        fail(case, "cannot read the PNG: %s" % e)
        return
    if (w, h) != size:
        fail(case, "the image is %dx%d, asked for %dx%d" % (w, h, size[0], size[1]))
        return
    counts = {}
    for r in rows:
        for px in r:
            counts[px] = counts.get(px, 0) + 1
    total = w * h
    off_bg = sum(c for px, c in counts.items() if not near(px, bg, 2))
    if off_bg < 0.03 * total:
        fail(case, "blank: only %d of %d pixels off the background" % (off_bg, total))
    if len(counts) < min_distinct:
        fail(case, "only %d distinct colours, want at least %d" % (len(counts), min_distinct))
    border = [px for px in rows[0] + rows[-1] + [r[0] for r in rows] + [r[-1] for r in rows] if not near(px, bg, 2)]
    if border:
        fail(case, "%d pixels of the cloud on the image's border: the fitted camera cut it off" % len(border))
    # The cloud spans most of the image along one side at least (the camera is fitted, not far away).
    xs = [x for r in rows for x, px in enumerate(r) if not near(px, bg, 2)]
    ys = [y for y, r in enumerate(rows) for px in r if not near(px, bg, 2)]
    if xs and (max(xs) - min(xs) + 1) / w < 0.7 and (max(ys) - min(ys) + 1) / h < 0.7:
        fail(case, "the cloud spans only %d x %d of %d x %d pixels: the camera is not fitted" % (max(xs) - min(xs) + 1, max(ys) - min(ys) + 1, w, h))
    for name, rgb in colours.items():
        share = sum(c for px, c in counts.items() if near(px, rgb, tol)) / total
        if share < min_share:
            fail(case, "the colour of %s, %s, covers %.4f of the image, want at least %.4f" % (name, rgb, share, min_share))
    print("ok   %s: %dx%d, %d distinct colours, %.1f%% off the background" % (case, w, h, len(counts), 100.0 * off_bg / total))


def render(tool, args, case):
    r = subprocess.run([tool] + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, timeout=TIMEOUT)
    if r.returncode != 0:
        fail(case, "exit status %d: %s" % (r.returncode, r.stderr.decode(errors="replace").strip()))
        return False
    return True


def expect_error(tool, args, case, want_in_line, env=None):
    """Exit status 1, exactly one line on stderr, naming the tool and holding want_in_line."""
    r = subprocess.run([tool] + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, timeout=TIMEOUT, env=env)
    err = r.stderr.decode(errors="replace")
    lines = err.splitlines()
    if r.returncode != 1:
        fail(case, "exit status %d, want 1 (stderr: %r)" % (r.returncode, err))
    elif len(lines) != 1:
        fail(case, "%d lines on stderr, want 1: %r" % (len(lines), err))
    elif not lines[0].startswith("pcl_mg_render: ") or want_in_line not in lines[0]:
        fail(case, "stderr %r does not name the tool and %r" % (lines[0], want_in_line))
    else:
        print("ok   %s: %s" % (case, lines[0]))


def main():
    if len(sys.argv) < 2:
        print(__doc__)
        return 2
    tool = os.path.join(sys.argv[1], "pcl_mg_render")
    if not os.access(tool, os.X_OK):
        print("SKIP: %s was not built (CMake found no PCL visualization component)" % tool)
        return SKIP
    if not os.environ.get("DISPLAY") and not shutil.which("xvfb-run"):
        print("SKIP: no X display and no xvfb-run: VTK needs an X server to render; install xvfb and xauth "
              "(scripts/setup-deps --render) to run this test")
        return SKIP
    work = sys.argv[2] if len(sys.argv) > 2 else tempfile.mkdtemp(prefix="render_test_")
    os.makedirs(work, exist_ok=True)
    f = make_files(work)
    out = lambda name: os.path.join(work, name + ".png")
    white = (255, 255, 255)

    # Two labels of clearly different colours (PCL's Glasbey palette: label 0 green, label 1 red).
    if render(tool, [f["labels"], out("labels"), "-size", "400x300"], "labels"):
        check_image("labels", out("labels"), (400, 300), white, {"label 0": (77, 175, 74), "label 1": (228, 26, 28)}, min_share=0.05, tol=2)
    # By normal: the floor +z -> (128, 128, 255), the wall +x -> (255, 128, 128).
    if render(tool, [f["normals"], out("normals"), "-color", "normal", "-size", "321x241", "-bc", "0,0,0"], "normal"):
        check_image("normal", out("normals"), (321, 241), (0, 0, 0), {"the floor (+z)": (128, 128, 255), "the wall (+x)": (255, 128, 128)},
                    min_share=0.02, tol=3)
    # Normals as lines over the cloud: the line colour appears.
    if render(tool, [f["normals"], out("normal_lines"), "-color", "fixed", "-fc", "200,200,200", "-normals", "10", "-normals_color", "255,0,0",
                     "-size", "400x300"], "normal lines"):
        check_image("normal lines", out("normal_lines"), (400, 300), white, {"the cloud": (200, 200, 200), "the normals": (255, 0, 0)},
                    min_share=0.002, tol=40)
    # A scalar field through the colour map: many colours.
    if render(tool, [f["field"], out("field"), "-color", "value", "-size", "400x300"], "field"):
        check_image("field", out("field"), (400, 300), white, {}, min_distinct=40)
    # Two clouds in two colours (ICP before / after).
    if render(tool, [f["labels"], "--second", f["second"], out("two"), "-fc", "20,60,200", "-sc", "230,120,30", "-size", "500x375"], "two clouds"):
        check_image("two clouds", out("two"), (500, 375), white, {"the first cloud": (20, 60, 200), "the second cloud": (230, 120, 30)},
                    min_share=0.03, tol=2)
    # A polyline over the cloud.
    if render(tool, [f["labels"], out("path"), "-color", "fixed", "-fc", "150,150,150", "-path", f["path"], "-path_color", "255,0,255",
                     "-size", "400x300"], "path"):
        check_image("path", out("path"), (400, 300), white, {"the cloud": (150, 150, 150), "the path": (255, 0, 255)}, min_share=0.004, tol=30)
    # A camera given as pcl_viewer's -cam (focal/pos/up), and -size as asked.
    if render(tool, [f["labels"], out("cam"), "-cam", "0,0,0/0,0,4/0,1,0", "-size", "300x300"], "-cam"):
        check_image("-cam", out("cam"), (300, 300), white, {"label 0": (77, 175, 74), "label 1": (228, 26, 28)}, min_share=0.05, tol=2)

    # Bad input: one line on stderr, exit status 1, no output.
    expect_error(tool, [os.path.join(work, "missing.pcd"), out("bad1")], "missing input", "missing.pcd")
    expect_error(tool, [f["labels"], out("bad2"), "-bogus", "1"], "unknown flag", "-bogus")
    for b in ("bad1", "bad2"):
        if os.path.exists(out(b)):
            fail("bad input", "%s was written" % out(b))
    # A failed render leaves the earlier output as it was, and no temporary file beside it.
    before = open(out("labels"), "rb").read()
    expect_error(tool, [f["labels"], out("labels"), "-color", "nosuchfield"], "failed render", "nosuchfield")
    if open(out("labels"), "rb").read() != before:
        fail("failed render", "the earlier output changed")
    left = [n for n in os.listdir(work) if ".tmp." in n]
    if left:
        fail("failed render", "temporary files left: %s" % left)
    # No display and no xvfb-run: one line that says what to install.
    empty = os.path.join(work, "empty_path")
    os.makedirs(empty, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "PCL_MG_RENDER_UNDER_XVFB")}
    env["PATH"] = empty
    expect_error(tool, [f["labels"], out("nodisplay")], "no display", "xvfb", env=env)

    if failures:
        print("%d failure(s)" % len(failures))
        return 1
    print("all render cases passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
