// pcl_mg_render: a PNG of one or two clouds through PCL's own visualization (pcl::visualization::PCLVisualizer
// on VTK), with nothing to click: coloured by a field, by normal or by the file's RGB, normals as short lines,
// a polyline (a geodesic path) over the cloud, a second cloud in a second colour (ICP before and after).
//
//   pcl_mg_render input.{pcd,ply,xyz,off} output.png [-color MODE] [--second cloud2] [-path path.ply]
//                 [-normals N] [-size WxH] [-cam SPEC | -view x,y,z -up x,y,z] [-ps N] [-bc r,g,b]
//
// VTK 9.1 as Debian builds it renders through X (vtkXOpenGLRenderWindow): even an offscreen window needs an X
// display, and without one VTK aborts. So the tool checks for a display first; with DISPLAY unset it runs
// itself again under `xvfb-run -a` (a virtual X server) when xvfb-run is installed, and otherwise stops with a
// one-line error that says so. The window is offscreen either way: nothing appears on a desktop.
// tool_common.h first: its helpers call quoted() unqualified on std::string, and once <iomanip> is in (PCL's
// visualization headers bring it) argument-dependent lookup would find std::quoted there instead.
#include "tool_common.h"

#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <map>
#include <sstream>
#include <string>
#include <vector>

#include <pcl/PolygonMesh.h>
#include <pcl/console/print.h>
#include <pcl/point_types.h>
#include <pcl/visualization/pcl_visualizer.h>
#include <pcl/visualization/point_cloud_color_handlers.h>

#include <vtkCamera.h>
#include <vtkImageData.h>
#include <vtkPNGWriter.h>
#include <vtkRenderWindow.h>
#include <vtkRenderer.h>
#include <vtkRendererCollection.h>
#include <vtkSmartPointer.h>
#include <vtkUnsignedCharArray.h>
#include <vtkWindowToImageFilter.h>

#ifdef PCL_MG_RENDER_HAVE_X11
#include <X11/Xlib.h>
#endif

using namespace pcl::console;

namespace {

namespace ex = pcl_multigpu_examples;
namespace vis = pcl::visualization;

/** The environment variable set when the tool runs itself again under xvfb-run (so that it never loops). */
const char* const kUnderXvfb = "PCL_MG_RENDER_UNDER_XVFB";

std::string
helpText (const std::string& prog)
{
  return "A PNG of one or two point clouds through PCL's visualization (PCLVisualizer, VTK), offscreen.\n\n"
         "Usage: " + prog + " input output.png [options]\n"
         "       " + prog + " target --second source output.png [options]   (two clouds, two colours)\n\n"
         "Colour (the first cloud):\n"
         "  -color MODE       auto (default), rgb, normal, label, fixed, or the name of any scalar field of the\n"
         "                    file (curvature, intensity, x, y, z, ...):\n"
         "                      rgb     the file's rgb / rgba (PLY red, green, blue)\n"
         "                      normal  the normal mapped to RGB, (n + 1) / 2 (normal_x, normal_y, normal_z)\n"
         "                      label   PCL's Glasbey palette by the field label (label 0 green, 1 red, 2 blue,\n"
         "                              ...); 4294967295 (unassigned, as pcl_mg_segment writes it) grey\n"
         "                      fixed   one colour, -fc\n"
         "                      FIELD   the field through a colour map (-lut, -range)\n"
         "                    auto: rgb if the file has it, else label, else normal, else fixed; fixed with\n"
         "                    --second or -fc\n"
         "  -lut NAME         the colour map of a field: viridis (default), jet, hsv, grey, blue2red\n"
         "  -range MIN,MAX    the field values at the ends of the map (default: the 1st and 99th percentiles\n"
         "                    of the field's finite values); points whose value is not finite are grey\n"
         "  -fc R,G,B         the first cloud's colour for fixed, 0..255 (default 70,130,180)\n"
         "  --second FILE     a second cloud, drawn in -sc over the first (ICP: target, then the source)\n"
         "  -sc R,G,B         the second cloud's colour (default 230,120,30)\n\n"
         "Overlays:\n"
         "  -normals N        draw every Nth normal of the first cloud as a line (needs normal_x, normal_y,\n"
         "                    normal_z), 1 <= N <= 1000000\n"
         "  -normals_scale L  the normals' length (default 2% of the bounding box diagonal)\n"
         "  -normals_color R,G,B  (default 40,40,40)\n"
         "  -path FILE        a polyline: the points of FILE in their order, joined by segments (a NaN point\n"
         "                    breaks the line), e.g. the path pcl_mg_geodesic writes; drawn over the points\n"
         "                    of the surface it lies on (moved toward the camera by three point sizes)\n"
         "  -path_color R,G,B (default 0,0,0)\n"
         "  -line_width W     the path's width in pixels, 0 < W <= 20 (default 3)\n\n"
         "View:\n"
         "  -size WxH         the image size in pixels, 16..8192 each (default 1200x900)\n"
         "  -ps N             point size in pixels, 1..64 (default: from the spacing of the points on the\n"
         "                    image, 1.5 sqrt(covered area / points of the front surface), within 1..8)\n"
         "  -bc R,G,B         background colour, 0..255 (default 255,255,255)\n"
         "  -edl              eye-dome lighting (PCLVisualizer::enableEDLRendering): shades the points by\n"
         "                    depth, which shows the shape of a cloud without normals\n"
         "  -view X,Y,Z       the fitted camera's direction, from the cloud toward the camera (default\n"
         "                    0.5,0.35,1: an oblique view from +z, the way pcl_viewer starts, turned about\n"
         "                    the up axis and raised)\n"
         "  -up X,Y,Z         the fitted camera's up direction (default 0,1,0; 0,0,1 for a scan of a street)\n"
         "  -zoom F           the fitted camera F times closer, 0.01 <= F <= 100 (default 1: everything in\n"
         "                    view; above 1 the middle fills the image, e.g. a lidar sweep's far outliers\n"
         "                    cut off)\n"
         "  -cam SPEC         the camera as pcl_viewer takes it (its -cam, the line its 'c' key prints, or a\n"
         "                    .cam file its 'j' key saves): clip/focal/pos/up/fovy/size/winpos, that is\n"
         "                    near,far/fx,fy,fz/px,py,pz/ux,uy,uz/fovy_radians/w,h/x,y; or just\n"
         "                    focal/pos/up. The size in it is used unless -size is given; winpos is ignored.\n"
         "  -h, --help        this help\n\n"
         "The fitted camera (without -cam): it looks along -view at the middle of everything drawn (both\n"
         "clouds and the path), up as close to -up as the view allows, with a 30 degree vertical view angle,\n"
         "from the distance at which every point fits the image with a 5% margin, centred on the image.\n\n"
         "Display: VTK as Debian builds it needs an X display, even offscreen. With DISPLAY unset the tool runs\n"
         "itself again under `xvfb-run -a` (Debian package xvfb; scripts/setup-deps --render installs it);\n"
         "without xvfb-run it stops with one line saying so. With DISPLAY set, that display is used (offscreen:\n"
         "no window appears).\n\n"
         "Input formats: " + std::string (ex::inputFormats ()) + ".\n"
         "The PNG is written to a temporary file in its folder and renamed, so a failed or interrupted run leaves\n"
         "an earlier output as it was.\n"
         "\"--\" ends the options (for a file whose name starts with '-').\n"
         "Exit status: 0 on success; 1 with one line on stderr for a bad command line, file, display or write.\n";
}

// ---------------------------------------------------------------------------------------------------
// Command-line values

struct Rgb
{
  int r = 0, g = 0, b = 0;
  double fr () const { return r / 255.0; }
  double fg () const { return g / 255.0; }
  double fb () const { return b / 255.0; }
};

/** "R,G,B" with each a whole number in 0..255. */
bool
parseRgb (const std::string& s, Rgb& c)
{
  std::vector<double> v;
  if (!ex::parseRealList (s, 3, v)) return false;
  for (double x : v)
    if (x < 0 || x > 255 || x != std::floor (x)) return false;
  c.r = static_cast<int> (v[0]);
  c.g = static_cast<int> (v[1]);
  c.b = static_cast<int> (v[2]);
  return true;
}

std::string
checkRgb (const std::string& s)
{
  Rgb c;
  return parseRgb (s, c) ? "" : "wants R,G,B (three whole numbers in 0..255), got " + ex::quoted (s);
}

/** "WxH", each a whole number in 16..8192. */
bool
parseSize (const std::string& s, int& w, int& h)
{
  const std::size_t x = s.find_first_of ("xX");
  if (x == std::string::npos) return false;
  long long a = 0, b = 0;
  std::string why;
  if (!ex::parseStrictInt (s.substr (0, x), 16, 8192, a, why) || !ex::parseStrictInt (s.substr (x + 1), 16, 8192, b, why)) return false;
  w = static_cast<int> (a);
  h = static_cast<int> (b);
  return true;
}

std::string
checkSize (const std::string& s)
{
  int w, h;
  return parseSize (s, w, h) ? "" : "wants WxH (two whole numbers in 16..8192, e.g. 1200x900), got " + ex::quoted (s);
}

std::string
checkDirection (const std::string& s)
{
  std::vector<double> v;
  if (!ex::parseRealList (s, 3, v)) return "wants x,y,z (three finite numbers), got " + ex::quoted (s);
  if (v[0] == 0 && v[1] == 0 && v[2] == 0) return "wants a direction, not 0,0,0";
  return "";
}

std::vector<std::string>
splitOn (const std::string& s, char sep)
{
  std::vector<std::string> out;
  std::size_t start = 0;
  while (true) {
    const std::size_t at = s.find (sep, start);
    out.push_back (s.substr (start, at == std::string::npos ? std::string::npos : at - start));
    if (at == std::string::npos) break;
    start = at + 1;
  }
  return out;
}

/** A camera given on the command line (-cam). */
struct CamSpec
{
  double focal[3] = {0, 0, 0}, pos[3] = {0, 0, 1}, up[3] = {0, 1, 0};
  bool have_clip = false, have_fovy = false, have_size = false;
  double clip[2] = {0, 0};
  double fovy_rad = 0;
  int w = 0, h = 0;
};

/** Parses -cam: pcl_viewer's seven parts clip/focal/pos/up/fovy/size/winpos, or focal/pos/up; a value that
 *  names a .cam file is read (its first non-empty line). Returns an error text, "" when good. */
std::string
parseCam (const std::string& arg, CamSpec& c)
{
  std::string s = arg;
  if (ex::extensionOf (arg) == ".cam") {
    std::string bytes;
    try {
      ex::checkInputPath (arg);
      bytes = ex::detail::readAll (arg);
    } catch (const ex::ToolError& e) {
      return std::string ("names a camera file: ") + e.what ();
    }
    std::istringstream is (bytes);
    s.clear ();
    std::string line;
    while (std::getline (is, line)) {
      while (!line.empty () && (line.back () == '\r' || line.back () == ' ')) line.pop_back ();
      if (!line.empty ()) {
        s = line;
        break;
      }
    }
    if (s.empty ()) return "names a camera file, " + arg + ", with no camera line in it";
  }
  const std::vector<std::string> part = splitOn (s, '/');
  const char* form = "wants clip/focal/pos/up/fovy/size/winpos (pcl_viewer's -cam) or focal/pos/up";
  if (part.size () != 7 && part.size () != 3) return std::string (form) + ", got " + ex::quoted (s);
  const std::size_t f0 = part.size () == 7 ? 1 : 0;
  std::vector<double> v;
  auto triple = [&] (std::size_t i, double* out, const char* what) -> std::string {
    if (!ex::parseRealList (part[i], 3, v)) return std::string ("'s ") + what + " wants x,y,z, got " + ex::quoted (part[i]);
    std::copy (v.begin (), v.end (), out);
    return "";
  };
  std::string why;
  if (!(why = triple (f0, c.focal, "focal point")).empty () || !(why = triple (f0 + 1, c.pos, "position")).empty () ||
      !(why = triple (f0 + 2, c.up, "view up")).empty ())
    return why;
  if (part.size () == 7) {
    if (!ex::parseRealList (part[0], 2, v) || !(v[0] > 0) || !(v[1] > v[0])) return "'s clipping range wants near,far with 0 < near < far, got " + ex::quoted (part[0]);
    c.clip[0] = v[0];
    c.clip[1] = v[1];
    c.have_clip = true;
    if (!ex::parseRealList (part[4], 1, v) || !(v[0] > 0) || !(v[0] < M_PI)) return "'s fovy wants an angle in radians in (0, pi), got " + ex::quoted (part[4]);
    c.fovy_rad = v[0];
    c.have_fovy = true;
    if (!ex::parseRealList (part[5], 2, v) || v[0] < 16 || v[0] > 8192 || v[1] < 16 || v[1] > 8192 || v[0] != std::floor (v[0]) || v[1] != std::floor (v[1]))
      return "'s window size wants w,h (whole numbers in 16..8192), got " + ex::quoted (part[5]);
    c.w = static_cast<int> (v[0]);
    c.h = static_cast<int> (v[1]);
    c.have_size = true;
    if (!ex::parseRealList (part[6], 2, v)) return "'s window position wants x,y, got " + ex::quoted (part[6]);
  }
  const double d[3] = {c.focal[0] - c.pos[0], c.focal[1] - c.pos[1], c.focal[2] - c.pos[2]};
  const double cr[3] = {d[1] * c.up[2] - d[2] * c.up[1], d[2] * c.up[0] - d[0] * c.up[2], d[0] * c.up[1] - d[1] * c.up[0]};
  if (d[0] == 0 && d[1] == 0 && d[2] == 0) return "has the camera's position at its focal point";
  if (cr[0] == 0 && cr[1] == 0 && cr[2] == 0) return "has a view up parallel to the view direction (or zero)";
  return "";
}

// ---------------------------------------------------------------------------------------------------
// The display

/** The full path of \a name found in PATH, or "". */
std::string
findInPath (const std::string& name)
{
  const char* p = std::getenv ("PATH");
  const std::string path = p ? p : "/usr/local/bin:/usr/bin:/bin";
  for (const std::string& dir : splitOn (path, ':')) {
    if (dir.empty ()) continue;
    const std::string f = dir + "/" + name;
    struct stat st;
    if (stat (f.c_str (), &st) == 0 && S_ISREG (st.st_mode) && access (f.c_str (), X_OK) == 0) return f;
  }
  return "";
}

/** Makes sure that VTK will find an X display (VTK aborts without one, even offscreen). With DISPLAY unset,
 *  runs the tool again under xvfb-run -a when it is installed (this call then does not return); otherwise
 *  throws a ToolError that says what to do. */
void
ensureDisplay (int argc, char** argv, int w, int h)
{
  const char* display = std::getenv ("DISPLAY");
  if (!display || !*display) {
    if (std::getenv (kUnderXvfb))
      throw ex::ToolError ("no X display even under xvfb-run (DISPLAY is unset): run it under a display, e.g. xvfb-run -a " + ex::toolName () + " ...");
    const std::string xvfb = findInPath ("xvfb-run");
    if (xvfb.empty ())
      throw ex::ToolError ("no X display (DISPLAY is unset) and xvfb-run is not installed: VTK needs one even offscreen; install xvfb and xauth "
                           "(scripts/setup-deps --render), then run it as is or as xvfb-run -a " + ex::toolName () + " ...");
    // xvfb-run calls xauth, and without it ends with a status of its own (3), not the tools' 1.
    if (findInPath ("xauth").empty ())
      throw ex::ToolError ("no X display (DISPLAY is unset), and xvfb-run needs xauth, which is not installed: install xauth "
                           "(scripts/setup-deps --render), or run it under a display");
    // The program itself, not argv[0] (which may have been found through PATH, or be relative).
    char self[4096];
    const ssize_t n = readlink ("/proc/self/exe", self, sizeof (self) - 1);
    if (n <= 0) throw ex::ToolError (std::string ("no X display, and cannot find this program to run it under xvfb-run: ") + std::strerror (errno));
    self[n] = '\0';
    setenv (kUnderXvfb, "1", 1);
    // A screen at least as large as the image (the window is offscreen, but some drivers clip to the screen).
    const std::string screen = "-screen 0 " + std::to_string (std::max (w, 1280)) + "x" + std::to_string (std::max (h, 1024)) + "x24";
    std::vector<std::string> args = {"xvfb-run", "-a", "-s", screen, self};
    for (int i = 1; i < argc; ++i) args.emplace_back (argv[i]);
    std::vector<char*> cargs;
    for (auto& a : args) cargs.push_back (&a[0]);
    cargs.push_back (nullptr);
    std::fflush (stdout);
    std::fflush (stderr);
    execv (xvfb.c_str (), cargs.data ());
    throw ex::ToolError ("no X display, and running " + xvfb + " failed: " + std::strerror (errno));
  }
#ifdef PCL_MG_RENDER_HAVE_X11
  Display* d = XOpenDisplay (nullptr);
  if (!d)
    throw ex::ToolError (std::string ("cannot open the X display DISPLAY=") + display + ": run it under xvfb-run -a " + ex::toolName () +
                         " ... (or unset DISPLAY, and it runs itself under xvfb-run)");
  XCloseDisplay (d);
#endif
}

// ---------------------------------------------------------------------------------------------------
// The clouds

/** The value of field \a f at each finite point of \a in (in the order of in.finite). */
std::vector<double>
fieldAtFinite (const ex::InputCloud& in, const pcl::PCLPointField& f)
{
  std::vector<double> v (in.kept.size ());
  for (std::size_t i = 0; i < in.kept.size (); ++i) v[i] = ex::fieldValue (in.blob, static_cast<std::size_t> (in.kept[i]), f);
  return v;
}

std::string
fieldList (const pcl::PCLPointCloud2& blob)
{
  std::string s;
  for (const auto& f : blob.fields)
    if (!f.name.empty () && f.name != "_") s += (s.empty () ? "" : " ") + f.name;
  return s;
}

bool
hasRgb (const pcl::PCLPointCloud2& blob)
{
  for (const char* n : {"rgb", "rgba"}) {
    const pcl::PCLPointField* f = ex::fieldNamed (blob, n);
    if (f && pcl::getFieldSize (f->datatype) == 4) return true;
  }
  return false;
}

bool
hasNormals (const ex::InputCloud& in)
{
  return static_cast<bool> (in.normals);
}

/** The value at fraction \a q (0..1) of the sorted finite values of \a v. */
double
quantile (std::vector<double> v, double q)
{
  v.erase (std::remove_if (v.begin (), v.end (), [] (double x) { return !std::isfinite (x); }), v.end ());
  if (v.empty ()) return 0.0;
  const std::size_t k = static_cast<std::size_t> (std::llround (q * static_cast<double> (v.size () - 1)));
  std::nth_element (v.begin (), v.begin () + static_cast<std::ptrdiff_t> (k), v.end ());
  return v[k];
}

/** The grey of points that have no colour of their own (no label, a non-finite value). */
const Rgb kGrey{150, 150, 150};

using V3 = std::array<double, 3>;

/** Everything drawn, for the camera's fit and the point size: the clouds' points read in place (each point
 *  type here starts with float x, y, z), then the path's, without a copy of a big cloud. */
class Scene
{
public:
  /** Adds a cloud drawn as points (\a as_points) or a path (counted in the fit, not in the point size). */
  template <typename PointT>
  void
  add (const typename pcl::PointCloud<PointT>::ConstPtr& c, bool as_points)
  {
    keep_.push_back (c);
    (as_points ? clouds_ : extra_).push_back ({reinterpret_cast<const unsigned char*> (c->points.data ()), sizeof (PointT), c->size ()});
    if (as_points) drawn_ += c->size ();
  }

  /** f (index, point) for the clouds' points, then (with \a with_extra) the path's. */
  template <typename F>
  void
  forEach (bool with_extra, F&& f) const
  {
    std::size_t i = 0;
    for (int part = 0; part < (with_extra ? 2 : 1); ++part)
      for (const Span& s : part == 0 ? clouds_ : extra_)
        for (std::size_t k = 0; k < s.n; ++k) {
          float xyz[3];
          std::memcpy (xyz, s.base + k * s.stride, sizeof (xyz));
          f (i++, V3{xyz[0], xyz[1], xyz[2]});
        }
  }

  /** The number of points drawn as points. */
  std::size_t drawn () const { return drawn_; }

private:
  struct Span
  {
    const unsigned char* base;
    std::size_t stride, n;
  };
  std::vector<Span> clouds_, extra_;
  std::vector<std::shared_ptr<const void>> keep_;
  std::size_t drawn_ = 0;
};

template <typename PointT>
void
addBounds (Scene& s, const std::shared_ptr<pcl::PointCloud<PointT>>& c)
{
  s.add<PointT> (c, true);
}

void
addGrey (vis::PCLVisualizer& viz, Scene& scene, const pcl::PointCloud<pcl::PointXYZ>::Ptr& c, const std::string& id)
{
  if (c->empty ()) return;
  vis::PointCloudColorHandlerCustom<pcl::PointXYZ> h (c, kGrey.r, kGrey.g, kGrey.b);
  viz.addPointCloud<pcl::PointXYZ> (c, h, id);
  addBounds (scene, c);
}

/** The points of \a pts as PointOut, those for which fill (i, q) sets q's colour or value and returns true;
 *  the others appended to \a grey (no normal, no label, no finite value: drawn in kGrey). */
template <typename PointOut, typename Fill>
typename pcl::PointCloud<PointOut>::Ptr
splitColoured (const pcl::PointCloud<pcl::PointXYZ>& pts, pcl::PointCloud<pcl::PointXYZ>& grey, Fill fill)
{
  typename pcl::PointCloud<PointOut>::Ptr c (new pcl::PointCloud<PointOut>);
  for (std::size_t i = 0; i < pts.size (); ++i) {
    PointOut q;
    q.x = pts[i].x;
    q.y = pts[i].y;
    q.z = pts[i].z;
    if (fill (i, q)) c->push_back (q);
    else grey.push_back (pts[i]);
  }
  return c;
}

struct ColourOptions
{
  std::string mode, lut = "viridis";
  bool have_range = false;
  double range[2] = {0, 0};
  Rgb fc{70, 130, 180};
};

/** Adds the first cloud, coloured as \a o says; returns a few words on the colouring for the summary (and the
 *  label colours, one line each, in \a legend). */
std::string
addFirstCloud (vis::PCLVisualizer& viz, Scene& scene, const ex::InputCloud& in, const ColourOptions& o, std::string& legend)
{
  const std::string& mode = o.mode;
  const auto& pts = *in.finite;
  if (mode == "fixed") {
    vis::PointCloudColorHandlerCustom<pcl::PointXYZ> h (in.finite, o.fc.r, o.fc.g, o.fc.b);
    viz.addPointCloud<pcl::PointXYZ> (in.finite, h, "cloud");
    addBounds (scene, in.finite);
    return "one colour " + std::to_string (o.fc.r) + "," + std::to_string (o.fc.g) + "," + std::to_string (o.fc.b);
  }
  if (mode == "rgb") {
    const pcl::PCLPointField* f = ex::fieldNamed (in.blob, "rgba");
    if (!f || pcl::getFieldSize (f->datatype) != 4) f = ex::fieldNamed (in.blob, "rgb");
    if (!f || pcl::getFieldSize (f->datatype) != 4) throw ex::ToolError (in.path + ": -color rgb, but the file has no rgb or rgba field (fields: " + fieldList (in.blob) + ")");
    pcl::PointCloud<pcl::PointXYZRGB>::Ptr c (new pcl::PointCloud<pcl::PointXYZRGB>);
    c->resize (pts.size ());
    for (std::size_t i = 0; i < pts.size (); ++i) {
      pcl::PointXYZRGB& q = (*c)[i];
      q.x = pts[i].x;
      q.y = pts[i].y;
      q.z = pts[i].z;
      std::uint32_t rgba;
      std::memcpy (&rgba, &in.blob.data[static_cast<std::size_t> (in.kept[i]) * in.blob.point_step + f->offset], 4);
      q.r = static_cast<std::uint8_t> (rgba >> 16);
      q.g = static_cast<std::uint8_t> (rgba >> 8);
      q.b = static_cast<std::uint8_t> (rgba);
    }
    vis::PointCloudColorHandlerRGBField<pcl::PointXYZRGB> h (c);
    viz.addPointCloud<pcl::PointXYZRGB> (c, h, "cloud");
    addBounds (scene, c);
    return "the file's " + f->name;
  }
  if (mode == "normal") {
    if (!hasNormals (in)) throw ex::ToolError (in.path + ": -color normal, but the file has no normal_x, normal_y, normal_z fields (fields: " + fieldList (in.blob) + ")");
    pcl::PointCloud<pcl::PointXYZ>::Ptr grey (new pcl::PointCloud<pcl::PointXYZ>);
    const auto c = splitColoured<pcl::PointXYZRGB> (pts, *grey, [&] (std::size_t i, pcl::PointXYZRGB& q) {
      const pcl::Normal& n = (*in.normals)[i];
      const double len = std::sqrt (double (n.normal_x) * n.normal_x + double (n.normal_y) * n.normal_y + double (n.normal_z) * n.normal_z);
      if (!std::isfinite (len) || len == 0) return false;
      auto byte = [len] (float v) { return static_cast<std::uint8_t> (std::lround (std::min (1.0, std::max (0.0, (v / len + 1.0) / 2.0)) * 255.0)); };
      q.r = byte (n.normal_x);
      q.g = byte (n.normal_y);
      q.b = byte (n.normal_z);
      return true;
    });
    if (!c->empty ()) {
      vis::PointCloudColorHandlerRGBField<pcl::PointXYZRGB> h (c);
      viz.addPointCloud<pcl::PointXYZRGB> (c, h, "cloud");
      addBounds (scene, c);
    }
    addGrey (viz, scene, grey, "cloud_no_normal");
    return "normal as RGB, (n + 1) / 2" + (grey->empty () ? std::string () : " (" + std::to_string (grey->size ()) + " points without a normal in grey)");
  }
  const pcl::PCLPointField* f = ex::fieldNamed (in.blob, mode);
  if (!f) throw ex::ToolError (in.path + ": -color " + mode + ", but the file has no field " + ex::quoted (mode) + " (fields: " + fieldList (in.blob) + ")");
  const std::vector<double> val = fieldAtFinite (in, *f);
  if (mode == "label") {
    pcl::PointCloud<pcl::PointXYZ>::Ptr grey (new pcl::PointCloud<pcl::PointXYZ>);
    std::map<std::uint32_t, std::size_t> count;
    const auto c = splitColoured<pcl::PointXYZL> (pts, *grey, [&] (std::size_t i, pcl::PointXYZL& q) {
      const double v = val[i];
      if (!std::isfinite (v) || v < 0 || v >= 4294967295.0 || v != std::floor (v)) return false;
      q.label = static_cast<std::uint32_t> (v);
      ++count[q.label];
      return true;
    });
    if (!c->empty ()) {
      vis::PointCloudColorHandlerLabelField<pcl::PointXYZL> h (c, true);
      viz.addPointCloud<pcl::PointXYZL> (c, h, "cloud");
      addBounds (scene, c);
    }
    addGrey (viz, scene, grey, "cloud_unlabelled");
    std::size_t shown = 0;
    for (const auto& kv : count) {
      if (++shown > 32) {
        legend += "  ... " + std::to_string (count.size () - 32) + " more labels\n";
        break;
      }
      const pcl::RGB& g = pcl::GlasbeyLUT::at (kv.first % pcl::GlasbeyLUT::size ());
      legend += "  label " + std::to_string (kv.first) + ": " + std::to_string (g.r) + "," + std::to_string (g.g) + "," + std::to_string (g.b) + " (" +
                std::to_string (kv.second) + " points)\n";
    }
    if (!grey->empty ()) legend += "  unassigned: " + std::to_string (kGrey.r) + "," + std::to_string (kGrey.g) + "," + std::to_string (kGrey.b) + " (" + std::to_string (grey->size ()) + " points)\n";
    return "label (" + std::to_string (count.size ()) + " labels, PCL's Glasbey palette)";
  }
  pcl::PointCloud<pcl::PointXYZ>::Ptr grey (new pcl::PointCloud<pcl::PointXYZ>);
  const auto c = splitColoured<pcl::PointXYZI> (pts, *grey, [&] (std::size_t i, pcl::PointXYZI& q) {
    const double v = val[i];
    if (!std::isfinite (v) || std::fabs (v) > std::numeric_limits<float>::max ()) return false;
    q.intensity = static_cast<float> (v);
    return true;
  });
  double lo = 0, hi = 0;
  if (!c->empty ()) {
    lo = o.have_range ? o.range[0] : quantile (val, 0.01);
    hi = o.have_range ? o.range[1] : quantile (val, 0.99);
    if (!(hi > lo)) {
      const double pad = std::max (1e-6, std::fabs (lo) * 1e-3);
      lo -= pad;
      hi += pad;
    }
    vis::PointCloudColorHandlerGenericField<pcl::PointXYZI> h (c, "intensity");
    viz.addPointCloud<pcl::PointXYZI> (c, h, "cloud");
    static const std::map<std::string, int> luts = {{"viridis", vis::PCL_VISUALIZER_LUT_VIRIDIS},
                                                    {"jet", vis::PCL_VISUALIZER_LUT_JET},
                                                    {"hsv", vis::PCL_VISUALIZER_LUT_HSV},
                                                    {"grey", vis::PCL_VISUALIZER_LUT_GREY},
                                                    {"blue2red", vis::PCL_VISUALIZER_LUT_BLUE2RED}};
    viz.setPointCloudRenderingProperties (vis::PCL_VISUALIZER_LUT, luts.at (o.lut), "cloud");
    viz.setPointCloudRenderingProperties (vis::PCL_VISUALIZER_LUT_RANGE, lo, hi, "cloud");
    addBounds (scene, c);
  }
  addGrey (viz, scene, grey, "cloud_no_value");
  std::ostringstream os;
  os << "field " << mode << " through " << o.lut << ", " << lo << " .. " << hi << (o.have_range ? "" : " (1st to 99th percentile)");
  if (!grey->empty ()) os << " (" << grey->size () << " points without a finite value in grey)";
  return os.str ();
}

/** The auto colour mode of a cloud: rgb, else label, else normal, else fixed. */
std::string
autoMode (const ex::InputCloud& in)
{
  if (hasRgb (in.blob)) return "rgb";
  if (ex::fieldNamed (in.blob, "label")) return "label";
  if (hasNormals (in)) return "normal";
  return "fixed";
}

// ---------------------------------------------------------------------------------------------------
// The camera

V3
sub (const V3& a, const V3& b)
{
  return {a[0] - b[0], a[1] - b[1], a[2] - b[2]};
}

double
dot (const V3& a, const V3& b)
{
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

V3
cross (const V3& a, const V3& b)
{
  return {a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]};
}

V3
normalized (const V3& a)
{
  const double n = std::sqrt (dot (a, a));
  return {a[0] / n, a[1] / n, a[2] / n};
}

/** The fitted camera: looks along -view_dir at the middle of the points, up as close to \a up_hint as the view
 *  allows, from the distance at which every point fits a view of \a fovy_deg (vertical) with a 5% margin, the
 *  image of the points centred. */
void
fitCamera (const Scene& scene, V3 view_dir, V3 up_hint, double fovy_deg, double aspect, double zoom, V3& pos, V3& focal, V3& up)
{
  const V3 back = normalized (view_dir); // from the scene toward the camera
  V3 right = cross (up_hint, back);
  if (dot (right, right) < 1e-12 * dot (up_hint, up_hint)) {
    // The up hint is along the view: take the coordinate axis most across it.
    const V3 axes[3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
    int best = 0;
    for (int a = 1; a < 3; ++a)
      if (std::fabs (dot (axes[a], back)) < std::fabs (dot (axes[best], back))) best = a;
    right = cross (axes[best], back);
  }
  right = normalized (right);
  up = normalized (cross (back, right));
  // The middle, in the camera's frame (orthographic extents), so that the picture is centred.
  double lo[3] = {std::numeric_limits<double>::max (), std::numeric_limits<double>::max (), std::numeric_limits<double>::max ()};
  double hi[3] = {-lo[0], -lo[1], -lo[2]};
  scene.forEach (true, [&] (std::size_t, const V3& p) {
    const double c[3] = {dot (p, right), dot (p, up), dot (p, back)};
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min (lo[a], c[a]);
      hi[a] = std::max (hi[a], c[a]);
    }
  });
  double mid[3] = {(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2};
  const double extent = std::max ({hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]});
  // Distance D along back from the focal point: a point at (u, v, w) relative to it fits when
  // |u| <= (D - w) tan(fovx/2) and |v| <= (D - w) tan(fovy/2). Under perspective the nearer points look
  // larger, so the middle on the image is not the middle in space: a few rounds move the focal point across
  // the view until the image of the points is centred, each with the distance that fits them.
  const double margin = 1.05;
  const double ty = std::tan (fovy_deg * M_PI / 360.0) / margin, tx = ty * aspect;
  double dist = 0;
  for (int round = 0; round < 4; ++round) {
    for (int a = 0; a < 3; ++a) focal[a] = mid[0] * right[a] + mid[1] * up[a] + mid[2] * back[a];
    dist = 0;
    scene.forEach (true, [&] (std::size_t, const V3& p) {
      const V3 q = sub (p, focal);
      const double u = dot (q, right), v = dot (q, up), w = dot (q, back);
      dist = std::max (dist, w + std::max (std::fabs (u) / tx, std::fabs (v) / ty));
    });
    // A single point (or points that all coincide): any distance shows it.
    if (!(dist > 0)) dist = extent > 0 ? extent : 1.0;
    // In front of the nearest point by a little, whatever the fit said.
    dist = std::max (dist, (hi[2] - mid[2]) + 1e-3 * std::max (extent, 1e-6));
    // Where the points fall on the image (tangent of the angle off the view axis), and the shift that centres it.
    double slo[2] = {std::numeric_limits<double>::max (), std::numeric_limits<double>::max ()}, shi[2] = {-slo[0], -slo[1]};
    scene.forEach (true, [&] (std::size_t, const V3& p) {
      const V3 q = sub (p, focal);
      const double depth = dist - dot (q, back);
      if (!(depth > 0)) return;
      const double s[2] = {dot (q, right) / depth, dot (q, up) / depth};
      for (int a = 0; a < 2; ++a) {
        slo[a] = std::min (slo[a], s[a]);
        shi[a] = std::max (shi[a], s[a]);
      }
    });
    if (!(shi[0] >= slo[0])) break;
    mid[0] += dist * (slo[0] + shi[0]) / 2;
    mid[1] += dist * (slo[1] + shi[1]) / 2;
  }
  for (int a = 0; a < 3; ++a) pos[a] = focal[a] + dist / zoom * back[a];
}

/** The point size (pixels) that closes the gaps between neighbouring points on the image. The points of
 *  \a scene's clouds are projected with the camera onto a grid of 8-pixel cells; in each cell only the points
 *  near the nearest one count (within 2% of the depth range of everything: the front surface, not the back of a closed
 *  model seen through it). Their spacing is sqrt (covered area / front points); the size is 1.5 times it (the
 *  gaps of a random sampling are wider than its mean spacing),
 *  rounded, within 1..8. */
int
autoPointSize (const Scene& scene, const V3& pos, const V3& focal, const V3& up_hint, double fovy_deg, int w, int h)
{
  const V3 back = normalized (sub (pos, focal));
  const V3 right = normalized (cross (up_hint, back)), up = cross (back, right);
  const double f_px = 0.5 * h / std::tan (fovy_deg * M_PI / 360.0);
  const int cell = 8, cw = (w + cell - 1) / cell, ch = (h + cell - 1) / cell;
  std::vector<double> nearest (static_cast<std::size_t> (cw) * static_cast<std::size_t> (ch), std::numeric_limits<double>::infinity ());
  const std::size_t n = scene.drawn ();
  // Each point's cell (or -1 off the image) and depth.
  std::vector<std::int32_t> at (n, -1);
  std::vector<float> depth (n, 0.f);
  double dlo = std::numeric_limits<double>::infinity (), dhi = -dlo;
  scene.forEach (false, [&] (std::size_t i, const V3& p) {
    const V3 q = sub (p, pos);
    const double d = -dot (q, back);
    if (!(d > 0)) return;
    const double x = 0.5 * w + f_px * dot (q, right) / d, y = 0.5 * h + f_px * dot (q, up) / d;
    if (!(x >= 0 && x < w && y >= 0 && y < h)) return;
    const std::size_t c = static_cast<std::size_t> (y / cell) * static_cast<std::size_t> (cw) + static_cast<std::size_t> (x / cell);
    at[i] = static_cast<std::int32_t> (c);
    depth[i] = static_cast<float> (d);
    nearest[c] = std::min (nearest[c], d);
    dlo = std::min (dlo, d);
    dhi = std::max (dhi, d);
  });
  const double tol = 0.02 * (dhi - dlo);
  std::size_t front = 0, cells = 0;
  for (std::size_t i = 0; i < n; ++i)
    if (at[i] >= 0 && depth[i] <= nearest[static_cast<std::size_t> (at[i])] + tol) ++front;
  for (double d : nearest) cells += std::isfinite (d);
  if (front == 0) return 1;
  const double spacing = std::sqrt (double (cells) * cell * cell / double (front));
  return static_cast<int> (std::min (8.0, std::max (1.0, std::round (1.5 * spacing))));
}

/** The path as PCL polylines: runs of consecutive finite points (a NaN point ends a run). Each point is drawn
 *  moved toward the camera at \a pos by three point sizes (\a point_size pixels at its depth, \a f_px the focal
 *  length in pixels): on the surface it lies on, the path is drawn over the points, which would hide half of
 *  it otherwise, while behind another part of the object it stays hidden. */
bool
addPath (vis::PCLVisualizer& viz, const ex::InputCloud& path, const Rgb& colour, double width, const V3& pos, double f_px, int point_size)
{
  pcl::PolygonMesh mesh;
  pcl::PointCloud<pcl::PointXYZ> lifted;
  for (const auto& p : path.finite->points) {
    const V3 to_cam = sub (pos, V3{p.x, p.y, p.z});
    const double d = std::sqrt (dot (to_cam, to_cam));
    const double lift = d > 0 ? std::min (0.5 * d, 3.0 * point_size * d / f_px) / d : 0.0;
    lifted.push_back (pcl::PointXYZ (static_cast<float> (p.x + lift * to_cam[0]), static_cast<float> (p.y + lift * to_cam[1]), static_cast<float> (p.z + lift * to_cam[2])));
  }
  pcl::toPCLPointCloud2 (lifted, mesh.cloud);
  pcl::Vertices run;
  std::size_t j = 0;
  for (std::size_t i = 0; i < path.all->size (); ++i) {
    const bool finite = j < path.kept.size () && static_cast<std::size_t> (path.kept[j]) == i;
    if (finite) run.vertices.push_back (static_cast<std::uint32_t> (j++));
    if (!finite || i + 1 == path.all->size ()) {
      if (run.vertices.size () >= 2) mesh.polygons.push_back (run);
      run.vertices.clear ();
    }
  }
  if (mesh.polygons.empty ()) return false;
  viz.addPolylineFromPolygonMesh (mesh, "path");
  viz.setShapeRenderingProperties (vis::PCL_VISUALIZER_COLOR, colour.fr (), colour.fg (), colour.fb (), "path");
  viz.setShapeRenderingProperties (vis::PCL_VISUALIZER_LINE_WIDTH, width, "path");
  return true;
}

// ---------------------------------------------------------------------------------------------------

int
run (int argc, char** argv)
{
  ex::ArgParser args (argc, argv, helpText (ex::toolName ()));
  std::string color = "auto", lut = "viridis", range, fc_s, sc_s, bc_s, nc_s, pc_s, size_s, view_s, up_s, cam_s, second, path_file;
  int normals_every = 0, ps = 0;
  double normals_scale = 0, line_width = 3, zoom = 1;
  bool edl = false;
  args.addString ("-color", color);
  args.addString ("-lut", lut, [] (const std::string& v) -> std::string {
    return v == "viridis" || v == "jet" || v == "hsv" || v == "grey" || v == "blue2red" ? "" : "wants viridis, jet, hsv, grey or blue2red, got " + ex::quoted (v);
  });
  args.addString ("-range", range, [] (const std::string& v) -> std::string {
    std::vector<double> t;
    return ex::parseRealList (v, 2, t) && t[1] > t[0] ? "" : "wants MIN,MAX with MIN < MAX, got " + ex::quoted (v);
  });
  args.addString ("-fc", fc_s, checkRgb);
  args.addString ("-sc", sc_s, checkRgb);
  args.addString ("-bc", bc_s, checkRgb);
  args.addString ("-normals_color", nc_s, checkRgb);
  args.addString ("-path_color", pc_s, checkRgb);
  args.addString ("-size", size_s, checkSize);
  args.addString ("-view", view_s, checkDirection);
  args.addString ("-up", up_s, checkDirection);
  args.addString ("-cam", cam_s);
  args.addString ("--second", second);
  args.addString ("-path", path_file);
  args.addInt ("-normals", normals_every, 1, 1000000);
  args.addReal ("-normals_scale", normals_scale, 0.0, false);
  args.addInt ("-ps", ps, 1, 64);
  args.addReal ("-line_width", line_width, 0.0, false, 20.0);
  args.addReal ("-zoom", zoom, 0.01, true, 100.0);
  args.addSwitch ("-edl", edl);
  if (!ex::parseToolArgs (args, {"the input file", "the output file"}, {"the input file", "the output file"})) return 0;
  if (args.given ("-cam") && (args.given ("-view") || args.given ("-up") || args.given ("-zoom"))) throw ex::UsageError ("give -cam or -view / -up / -zoom, not both");
  static const char* const kModes[] = {"auto", "rgb", "normal", "label", "fixed"};
  const bool field_mode = std::find (std::begin (kModes), std::end (kModes), color) == std::end (kModes);
  if ((args.given ("-lut") || args.given ("-range")) && !field_mode) throw ex::UsageError ("-lut and -range go with -color FIELD (a field of the file), not -color " + color);
  if (args.given ("-fc") && color != "auto" && color != "fixed") throw ex::UsageError ("-fc goes with -color fixed, not -color " + color);
  if (args.given ("-sc") && !args.given ("--second")) throw ex::UsageError ("-sc goes with --second");
  if ((args.given ("-normals_scale") || args.given ("-normals_color")) && !args.given ("-normals")) throw ex::UsageError ("-normals_scale and -normals_color go with -normals");
  if ((args.given ("-path_color") || args.given ("-line_width")) && !args.given ("-path")) throw ex::UsageError ("-path_color and -line_width go with -path");
  CamSpec cam;
  if (args.given ("-cam")) {
    const std::string why = parseCam (cam_s, cam);
    if (!why.empty ()) throw ex::UsageError ("-cam " + why);
  }
  int width = 1200, height = 900;
  if (args.given ("-size")) parseSize (size_s, width, height);
  else if (cam.have_size) {
    width = cam.w;
    height = cam.h;
  }
  ColourOptions co;
  co.mode = color;
  co.lut = lut;
  if (args.given ("-range")) {
    std::vector<double> t;
    ex::parseRealList (range, 2, t);
    co.have_range = true;
    co.range[0] = t[0];
    co.range[1] = t[1];
  }
  if (args.given ("-fc")) parseRgb (fc_s, co.fc);
  Rgb sc{230, 120, 30}, bc{255, 255, 255}, nc{40, 40, 40}, pc{0, 0, 0};
  if (args.given ("-sc")) parseRgb (sc_s, sc);
  if (args.given ("-bc")) parseRgb (bc_s, bc);
  if (args.given ("-normals_color")) parseRgb (nc_s, nc);
  if (args.given ("-path_color")) parseRgb (pc_s, pc);
  V3 view_dir{0.5, 0.35, 1.0}, up_hint{0, 1, 0};
  std::vector<double> t;
  if (args.given ("-view") && ex::parseRealList (view_s, 3, t)) view_dir = {t[0], t[1], t[2]};
  if (args.given ("-up") && ex::parseRealList (up_s, 3, t)) up_hint = {t[0], t[1], t[2]};

  const std::string in_file = args.positional ()[0], out_file = args.positional ()[1];
  // What can be refused without a display is refused first: no X server is started for a bad command line.
  ex::checkInputPath (in_file);
  if (!second.empty ()) ex::checkInputPath (second);
  if (!path_file.empty ()) ex::checkInputPath (path_file);
  ex::checkOutputPath (out_file, {".png"});
  ensureDisplay (argc, argv, width, height);

  const ex::InputCloud in = ex::loadCloud (in_file);
  if (color == "auto") co.mode = second.empty () && !args.given ("-fc") ? autoMode (in) : "fixed";
  ex::InputCloud in2, path;
  if (!second.empty ()) in2 = ex::loadCloud (second);
  if (!path_file.empty ()) path = ex::loadCloud (path_file);
  if (normals_every > 0 && !hasNormals (in))
    throw ex::ToolError (in.path + ": -normals, but the file has no normal_x, normal_y, normal_z fields (fields: " + fieldList (in.blob) + ")");

  std::string summary, legend;
  std::vector<unsigned char> png;
  int got_w = 0, got_h = 0;
  {
    // VTK and PCL report their errors on stderr over several lines: held here, and told in the one line of the
    // error if the render fails (released on stderr when it goes through).
    ex::CapturedStderr said;
    vis::PCLVisualizer viz ("pcl_mg_render", false);
    vtkRenderWindow* win = viz.getRenderWindow ();
    win->SetOffScreenRendering (1);
    viz.setShowFPS (false);
    viz.setBackgroundColor (bc.fr (), bc.fg (), bc.fb ());
    viz.setSize (width, height);
    Scene scene;
    summary = addFirstCloud (viz, scene, in, co, legend);
    if (!second.empty ()) {
      vis::PointCloudColorHandlerCustom<pcl::PointXYZ> h (in2.finite, sc.r, sc.g, sc.b);
      viz.addPointCloud<pcl::PointXYZ> (in2.finite, h, "second");
      addBounds (scene, in2.finite);
    }
    // The bounding box diagonal (the normals' default length).
    double bb_lo[3] = {std::numeric_limits<double>::max (), std::numeric_limits<double>::max (), std::numeric_limits<double>::max ()};
    double bb_hi[3] = {-bb_lo[0], -bb_lo[1], -bb_lo[2]};
    scene.forEach (false, [&] (std::size_t, const V3& p) {
      for (int a = 0; a < 3; ++a) {
        bb_lo[a] = std::min (bb_lo[a], p[a]);
        bb_hi[a] = std::max (bb_hi[a], p[a]);
      }
    });
    const double diag = std::sqrt ((bb_hi[0] - bb_lo[0]) * (bb_hi[0] - bb_lo[0]) + (bb_hi[1] - bb_lo[1]) * (bb_hi[1] - bb_lo[1]) + (bb_hi[2] - bb_lo[2]) * (bb_hi[2] - bb_lo[2]));
    std::size_t normals_drawn = 0;
    if (normals_every > 0) {
      pcl::PointCloud<pcl::PointXYZ>::Ptr at (new pcl::PointCloud<pcl::PointXYZ>);
      pcl::PointCloud<pcl::Normal>::Ptr nn (new pcl::PointCloud<pcl::Normal>);
      for (std::size_t i = 0; i < in.finite->size (); ++i) {
        const pcl::Normal& n = (*in.normals)[i];
        if (!std::isfinite (n.normal_x) || !std::isfinite (n.normal_y) || !std::isfinite (n.normal_z)) continue;
        const double len = std::sqrt (double (n.normal_x) * n.normal_x + double (n.normal_y) * n.normal_y + double (n.normal_z) * n.normal_z);
        if (!(len > 0)) continue;
        at->push_back ((*in.finite)[i]);
        nn->push_back (pcl::Normal (static_cast<float> (n.normal_x / len), static_cast<float> (n.normal_y / len), static_cast<float> (n.normal_z / len)));
      }
      const double scale = normals_scale > 0 ? normals_scale : 0.02 * (diag > 0 ? diag : 1.0);
      if (!at->empty ()) {
        viz.addPointCloudNormals<pcl::PointXYZ, pcl::Normal> (at, nn, normals_every, scale, "normals");
        viz.setPointCloudRenderingProperties (vis::PCL_VISUALIZER_COLOR, nc.fr (), nc.fg (), nc.fb (), "normals");
        normals_drawn = (at->size () + static_cast<std::size_t> (normals_every) - 1) / static_cast<std::size_t> (normals_every);
      }
    }
    // The path counts in the camera's fit, but is drawn once the camera is known (addPath).
    if (!path_file.empty ())
      scene.add<pcl::PointXYZ> (path.finite, false);
    if (edl) viz.enableEDLRendering ();

    vtkRenderer* ren = win->GetRenderers ()->GetFirstRenderer ();
    vtkCamera* c = ren->GetActiveCamera ();
    if (args.given ("-cam")) {
      c->SetFocalPoint (cam.focal);
      c->SetPosition (cam.pos);
      c->SetViewUp (cam.up);
      c->SetUseHorizontalViewAngle (0);
      c->SetViewAngle (cam.have_fovy ? cam.fovy_rad * 180.0 / M_PI : 30.0);
      if (cam.have_clip) c->SetClippingRange (cam.clip);
      else ren->ResetCameraClippingRange ();
    } else {
      V3 pos, focal, up;
      fitCamera (scene, view_dir, up_hint, 30.0, double (width) / double (height), zoom, pos, focal, up);
      c->SetUseHorizontalViewAngle (0);
      c->SetViewAngle (30.0);
      c->SetFocalPoint (focal.data ());
      c->SetPosition (pos.data ());
      c->SetViewUp (up.data ());
      ren->ResetCameraClippingRange ();
    }
    // The point size: as given, or from the spacing of the points on the image (autoPointSize).
    int point_size = ps;
    if (point_size == 0) {
      V3 p, f, u;
      c->GetPosition (p.data ());
      c->GetFocalPoint (f.data ());
      c->GetViewUp (u.data ());
      point_size = autoPointSize (scene, p, f, u, c->GetViewAngle (), width, height);
    }
    for (const char* id : {"cloud", "cloud_no_normal", "cloud_unlabelled", "cloud_no_value", "second"})
      if (viz.contains (id)) viz.setPointCloudRenderingProperties (vis::PCL_VISUALIZER_POINT_SIZE, point_size, id);
    bool path_drawn = false;
    if (!path_file.empty ()) {
      V3 p;
      c->GetPosition (p.data ());
      path_drawn = addPath (viz, path, pc, line_width, p, 0.5 * height / std::tan (c->GetViewAngle () * M_PI / 360.0), point_size);
      if (!(args.given ("-cam") && cam.have_clip)) ren->ResetCameraClippingRange ();
    }
    win->Render ();

    vtkSmartPointer<vtkWindowToImageFilter> grab = vtkSmartPointer<vtkWindowToImageFilter>::New ();
    grab->SetInput (win);
    grab->SetInputBufferTypeToRGB ();
    grab->ReadFrontBufferOff ();
    grab->Update ();
    int* dims = grab->GetOutput ()->GetDimensions ();
    got_w = dims[0];
    got_h = dims[1];
    vtkSmartPointer<vtkPNGWriter> writer = vtkSmartPointer<vtkPNGWriter>::New ();
    writer->SetWriteToMemory (1);
    writer->SetInputConnection (grab->GetOutputPort ());
    writer->Write ();
    vtkUnsignedCharArray* bytes = writer->GetResult ();
    if (bytes && bytes->GetNumberOfValues () > 0) png.assign (bytes->GetPointer (0), bytes->GetPointer (0) + bytes->GetNumberOfValues ());
    const std::string vtk_said = said.text ();
    if (png.empty ()) throw ex::ToolError ("VTK made no image" + (vtk_said.empty () ? std::string () : " (VTK said: " + vtk_said + ")"));
    if (got_w != width || got_h != height)
      throw ex::ToolError ("VTK made a " + std::to_string (got_w) + "x" + std::to_string (got_h) + " image, not the " + std::to_string (width) + "x" + std::to_string (height) +
                           " asked for" + (vtk_said.empty () ? std::string () : " (VTK said: " + vtk_said + ")"));
    if (!vtk_said.empty ()) std::fprintf (stderr, "%s\n", vtk_said.c_str ());
    std::ostringstream os;
    os << in.path << ", " << in.finite->size () << " points, coloured by " << summary;
    if (!second.empty ()) os << "; " << in2.path << ", " << in2.finite->size () << " points in " << sc.r << "," << sc.g << "," << sc.b;
    if (normals_every > 0) os << "; " << normals_drawn << " normals (every " << normals_every << ")";
    if (path_drawn) os << "; path " << path.path << " (" << path.finite->size () << " points)";
    os << "; point size " << point_size;
    double p[3], f[3], u[3];
    c->GetPosition (p);
    c->GetFocalPoint (f);
    c->GetViewUp (u);
    double clip[2];
    c->GetClippingRange (clip);
    // The camera as pcl_viewer's -cam takes it (so a view can be given back, or refined).
    std::ostringstream cs;
    cs.precision (7);
    cs << clip[0] << "," << clip[1] << "/" << f[0] << "," << f[1] << "," << f[2] << "/" << p[0] << "," << p[1] << "," << p[2] << "/" << u[0] << "," << u[1] << ","
       << u[2] << "/" << c->GetViewAngle () * M_PI / 180.0 << "/" << width << "," << height << "/0,0";
    summary = os.str () + "\nCamera: -cam " + cs.str ();
  }
  ex::AtomicFile out (out_file);
  out.write (png.data (), png.size ());
  out.commit ();
  print_info ("Rendered %s\n", summary.c_str ());
  if (!legend.empty ()) print_info ("Colours:\n%s", legend.c_str ());
  print_info ("Wrote %s (%dx%d PNG)\n", out_file.c_str (), got_w, got_h);
  return 0;
}

} // namespace

int
main (int argc, char** argv)
{
  return pcl_multigpu_examples::runTool (argc, argv, [&] { return run (argc, argv); });
}
