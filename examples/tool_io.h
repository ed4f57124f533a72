/** \file tool_io.h
 *  \brief What every tool reads and writes through: input files checked before PCL's readers see them,
 *  outputs written to a temporary file and renamed, so that no run loses data.
 *
 *  Why not pcl::io alone: the tools went on from an error of PCL's readers (an empty file crashed them), a
 *  directory given as input made them hang, and PCL's ASCII readers read a non-numeric token ("abc",
 *  "0x1p3") as a number without a word. So the input is checked here first (the file's kind, its header
 *  against what it holds, every ASCII token), and PCL's reader only runs on a file that passed. PCL's
 *  writers write in place: a failed write left a 0-byte or torn file where the earlier output (or the
 *  input) was, at times with exit status 0. So the outputs are written here, every write's result looked
 *  at, flushed to the disk, then renamed over the output. */
#pragma once

#include <fcntl.h>
#include <signal.h>
#include <sys/stat.h>
#include <sys/types.h>
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <limits>
#include <sstream>
#include <string>
#include <type_traits>
#include <vector>

#include <pcl/PCLPointCloud2.h>
#include <pcl/common/io.h>
#include <pcl/console/print.h>
#include <pcl/conversions.h>
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include "tool_args.h"

namespace pcl_multigpu_examples {

/** \brief The formats the tools read, for the messages and the help. */
inline const char*
inputFormats ()
{
  return ".pcd (ascii, binary, binary_compressed), .ply (ascii, binary; the vertices), .xyz (x y z [nx ny nz] per line), .off (the vertices)";
}

namespace detail {

/** \brief Silences PCL's console while alive: the tools report a bad file in one line of their own. */
class QuietPcl
{
public:
  QuietPcl () : old_ (pcl::console::getVerbosityLevel ()) { pcl::console::setVerbosityLevel (pcl::console::L_ALWAYS); }
  ~QuietPcl () { pcl::console::setVerbosityLevel (old_); }

private:
  pcl::console::VERBOSITY_LEVEL old_;
};

inline std::string
lower (std::string s)
{
  for (char& c : s) c = static_cast<char> (std::tolower (static_cast<unsigned char> (c)));
  return s;
}

/** \brief Whether the whole token is a decimal number ([+-]digits[.digits][e[+-]digits]), or nan / inf /
 *  infinity (any case, signed), as PCL writes them. Narrower than strtod on purpose: PCL's readers parse
 *  with a stream, which reads "0x1p3" as 0 and "1.5" into an integer field as 1 without a word, so what
 *  they would misread is refused here. */
inline bool
isNumber (const std::string& t)
{
  std::size_t i = 0;
  if (i < t.size () && (t[i] == '+' || t[i] == '-')) ++i;
  const std::string rest = lower (t.substr (i));
  if (rest == "nan" || rest == "inf" || rest == "infinity") return true;
  auto digits = [&] {
    const std::size_t from = i;
    while (i < t.size () && std::isdigit (static_cast<unsigned char> (t[i]))) ++i;
    return i - from;
  };
  std::size_t mantissa = digits ();
  if (i < t.size () && t[i] == '.') {
    ++i;
    mantissa += digits ();
  }
  if (mantissa == 0) return false;
  if (i < t.size () && (t[i] == 'e' || t[i] == 'E')) {
    ++i;
    if (i < t.size () && (t[i] == '+' || t[i] == '-')) ++i;
    if (digits () == 0) return false;
  }
  return i == t.size ();
}

/** \brief Whether the token is a whole number (for the integer fields of a PCD file). */
inline bool
isInteger (const std::string& t)
{
  std::size_t i = (!t.empty () && (t[0] == '+' || t[0] == '-')) ? 1 : 0;
  if (i == t.size ()) return false;
  for (; i < t.size (); ++i)
    if (!std::isdigit (static_cast<unsigned char> (t[i]))) return false;
  return true;
}

inline std::vector<std::string>
splitWords (const std::string& line)
{
  std::vector<std::string> w;
  std::istringstream is (line);
  std::string t;
  while (is >> t) w.push_back (t);
  return w;
}

inline bool
blankLine (const std::string& line)
{
  return std::all_of (line.begin (), line.end (), [] (char c) { return std::isspace (static_cast<unsigned char> (c)) != 0; });
}

inline bool
parseCount (const std::string& s, std::uint64_t& v)
{
  long long x = 0;
  std::string why;
  if (!parseStrictInt (s, 0, std::numeric_limits<std::int32_t>::max (), x, why)) return false;
  v = static_cast<std::uint64_t> (x);
  return true;
}

/** \brief The whole file (the checks of ASCII formats look at every token). */
inline std::string
readAll (const std::string& path)
{
  std::ifstream f (path, std::ios::binary);
  if (!f) throw ToolError ("cannot open " + path + ": " + std::strerror (errno));
  std::string s ((std::istreambuf_iterator<char> (f)), std::istreambuf_iterator<char> ());
  if (f.bad ()) throw ToolError ("cannot read " + path + ": " + std::strerror (errno));
  return s;
}

/** \brief A PCD file's header and data, checked: the header is well formed, the data holds exactly the
 *  points it claims, and every ASCII token is a number. Throws ToolError naming the file. file_size > 0:
 *  `bytes` is only the file's beginning (through its header) and file_size its length, for a binary
 *  PCD whose data is read elsewhere (readPcdShare). */
inline void
checkPcd (const std::string& path, const std::string& bytes, std::uint64_t file_size = 0)
{
  std::size_t pos = 0;
  std::vector<std::string> fields, sizes, types, counts;
  std::uint64_t width = 0, height = 1, points = 0;
  bool have_width = false, have_points = false;
  std::string data;
  while (pos < bytes.size ()) {
    std::size_t eol = bytes.find ('\n', pos);
    if (eol == std::string::npos) eol = bytes.size ();
    const std::string line = bytes.substr (pos, eol - pos);
    pos = std::min (bytes.size (), eol + 1);
    const std::vector<std::string> w = splitWords (line);
    if (w.empty () || w[0][0] == '#') continue;
    const std::string key = w[0];
    const std::vector<std::string> rest (w.begin () + 1, w.end ());
    if (key == "VERSION" || key == "VIEWPOINT") continue;
    if (key == "FIELDS" || key == "COLUMNS") fields = rest;
    else if (key == "SIZE") sizes = rest;
    else if (key == "TYPE") types = rest;
    else if (key == "COUNT") counts = rest;
    else if (key == "WIDTH") {
      if (rest.size () != 1 || !parseCount (rest[0], width)) throw ToolError (path + ": bad WIDTH in the PCD header");
      have_width = true;
    } else if (key == "HEIGHT") {
      if (rest.size () != 1 || !parseCount (rest[0], height)) throw ToolError (path + ": bad HEIGHT in the PCD header");
    } else if (key == "POINTS") {
      if (rest.size () != 1 || !parseCount (rest[0], points)) throw ToolError (path + ": bad POINTS in the PCD header");
      have_points = true;
    } else if (key == "DATA") {
      if (rest.size () != 1) throw ToolError (path + ": bad DATA line in the PCD header");
      data = lower (rest[0]);
      break;
    } else {
      throw ToolError (path + ": not a PCD file (unknown header line " + pcl_multigpu_examples::quoted (key) + ")");
    }
  }
  if (data.empty ()) throw ToolError (path + ": not a PCD file (no DATA line)");
  if (fields.empty () || !have_width) throw ToolError (path + ": the PCD header lacks FIELDS or WIDTH");
  if (sizes.size () != fields.size () || types.size () != fields.size () || (!counts.empty () && counts.size () != fields.size ()))
    throw ToolError (path + ": the PCD header's FIELDS, SIZE, TYPE and COUNT disagree in length");
  if (!have_points) points = width * height;
  if (points != width * height)
    throw ToolError (path + ": the PCD header's POINTS (" + std::to_string (points) + ") is not WIDTH x HEIGHT (" + std::to_string (width * height) + ")");
  bool has_x = false, has_y = false, has_z = false;
  std::uint64_t values = 0, point_bytes = 0;
  std::vector<bool> integer; // per value of a point: whether its field is an integer one
  for (std::size_t i = 0; i < fields.size (); ++i) {
    std::uint64_t sz = 0, ct = 1;
    if (!parseCount (sizes[i], sz) || (sz != 1 && sz != 2 && sz != 4 && sz != 8)) throw ToolError (path + ": bad SIZE " + pcl_multigpu_examples::quoted (sizes[i]) + " in the PCD header");
    if (types[i] != "F" && types[i] != "I" && types[i] != "U") throw ToolError (path + ": bad TYPE " + pcl_multigpu_examples::quoted (types[i]) + " in the PCD header");
    if (types[i] == "F" && sz != 4 && sz != 8) throw ToolError (path + ": bad SIZE " + sizes[i] + " of the float field " + pcl_multigpu_examples::quoted (fields[i]) + " in the PCD header");
    if (!counts.empty () && (!parseCount (counts[i], ct) || ct < 1 || ct > (1u << 20))) throw ToolError (path + ": bad COUNT " + pcl_multigpu_examples::quoted (counts[i]) + " in the PCD header");
    if ((fields[i] == "x" || fields[i] == "y" || fields[i] == "z") && ct != 1) throw ToolError (path + ": the PCD field " + fields[i] + " has COUNT " + counts[i] + ", want 1");
    values += ct;
    integer.insert (integer.end (), ct, types[i] != "F");
    point_bytes += sz * ct;
    has_x |= fields[i] == "x";
    has_y |= fields[i] == "y";
    has_z |= fields[i] == "z";
  }
  if (!has_x || !has_y || !has_z) throw ToolError (path + ": the PCD file has no x, y, z fields");
  if (points == 0) throw ToolError (path + ": the file has no points");
  if (data == "ascii") {
    std::uint64_t lines = 0, line_no = 0;
    // Line numbers count from the file's first line, for the message.
    for (std::size_t i = 0; i < pos; ++i) line_no += bytes[i] == '\n';
    while (pos < bytes.size ()) {
      std::size_t eol = bytes.find ('\n', pos);
      if (eol == std::string::npos) eol = bytes.size ();
      const std::string line = bytes.substr (pos, eol - pos);
      pos = std::min (bytes.size (), eol + 1);
      ++line_no;
      // PCL's reader skips an empty line, but reads a line of spaces as a point of NaN (and so drops the
      // file's last point): refused.
      if (line.empty ()) continue;
      if (blankLine (line)) throw ToolError (path + ": line " + std::to_string (line_no) + " is blank (spaces only) in the data");
      const std::vector<std::string> w = splitWords (line);
      if (lines == points) throw ToolError (path + ": holds more data than the " + std::to_string (points) + " points its header claims (line " + std::to_string (line_no) + ")");
      if (w.size () != values)
        throw ToolError (path + ": line " + std::to_string (line_no) + " has " + std::to_string (w.size ()) + " values, the header wants " + std::to_string (values));
      for (std::size_t v = 0; v < w.size (); ++v) {
        if (integer[v] ? !isInteger (w[v]) : !isNumber (w[v]))
          throw ToolError (path + ": line " + std::to_string (line_no) + ": " + pcl_multigpu_examples::quoted (w[v]) + " is not " + (integer[v] ? "a whole number" : "a number"));
      }
      ++lines;
    }
    if (lines < points)
      throw ToolError (path + ": the header claims " + std::to_string (points) + " points, the file holds " + std::to_string (lines));
  } else if (data == "binary") {
    // Compared by division: points x point_bytes may not fit 64 bits in a hostile header.
    const std::uint64_t have = (file_size ? file_size : bytes.size ()) - pos;
    if (have / point_bytes < points)
      throw ToolError (path + ": the header claims " + std::to_string (points) + " points, the file holds " + std::to_string (have / point_bytes) +
                       " (truncated)");
  } else if (data == "binary_compressed") {
    std::uint32_t comp = 0, raw = 0;
    if (bytes.size () - pos < 8) throw ToolError (path + ": truncated (no compressed data)");
    std::memcpy (&comp, bytes.data () + pos, 4);
    std::memcpy (&raw, bytes.data () + pos + 4, 4);
    if (point_bytes > 0xffffffffu || points > 0xffffffffu / point_bytes || raw != points * point_bytes)
      throw ToolError (path + ": the compressed data holds " + std::to_string (raw) + " bytes, the header's " + std::to_string (points) + " points need " +
                       std::to_string (points * point_bytes));
    if (bytes.size () - pos - 8 < comp) throw ToolError (path + ": truncated (the compressed data is cut short)");
  } else {
    throw ToolError (path + ": unknown PCD DATA type " + pcl_multigpu_examples::quoted (data));
  }
}

/** \brief A PLY element's name in the plural, for the messages ("vertex" -> "vertices"). */
inline std::string
plural (const std::string& element)
{
  return element == "vertex" ? "vertices" : element + "s";
}

struct PlyProperty
{
  std::string name;
  int size = 0;       ///< bytes of the value (scalar) or of a list's items
  int count_size = 0; ///< bytes of a list's count; 0 for a scalar
  bool real = false;  ///< float or double values (else whole numbers)
};

struct PlyElement
{
  std::string name;
  std::uint64_t count = 0;
  std::vector<PlyProperty> props;
};

inline int
plyTypeSize (const std::string& t)
{
  if (t == "char" || t == "uchar" || t == "int8" || t == "uint8") return 1;
  if (t == "short" || t == "ushort" || t == "int16" || t == "uint16") return 2;
  if (t == "int" || t == "uint" || t == "int32" || t == "uint32" || t == "float" || t == "float32") return 4;
  if (t == "double" || t == "float64") return 8;
  return 0;
}

inline bool
plyTypeReal (const std::string& t)
{
  return t == "float" || t == "float32" || t == "double" || t == "float64";
}

/** \brief A list's count read from binary PLY data (1, 2 or 4 bytes; a negative signed count reads as a
 *  huge one, which the size checks then refuse). */
inline std::uint64_t
plyCount (const unsigned char* p, int size, bool big_endian)
{
  std::uint64_t v = 0;
  for (int b = 0; b < size; ++b) v = (v << 8) | p[big_endian ? b : size - 1 - b];
  return v;
}

/** \brief A PLY file's header and data, checked: a vertex element with x, y, z and at least one vertex, every
 *  element's records present (binary: the bytes; ASCII: every token a number), nothing after them. */
inline void
checkPly (const std::string& path, const std::string& bytes)
{
  if (bytes.compare (0, 3, "ply") != 0 || (bytes.size () > 3 && bytes[3] != '\n' && bytes[3] != '\r')) throw ToolError (path + ": not a PLY file");
  std::size_t pos = 0;
  std::string format;
  std::vector<PlyElement> elements;
  bool ended = false;
  while (pos < bytes.size ()) {
    std::size_t eol = bytes.find ('\n', pos);
    if (eol == std::string::npos) break;
    const std::string line = bytes.substr (pos, eol - pos);
    pos = eol + 1;
    const std::vector<std::string> w = splitWords (line);
    if (w.empty () || w[0] == "ply" || w[0] == "comment" || w[0] == "obj_info") continue;
    if (w[0] == "end_header") {
      ended = true;
      break;
    }
    if (w[0] == "format") {
      if (w.size () != 3 || (w[1] != "ascii" && w[1] != "binary_little_endian" && w[1] != "binary_big_endian"))
        throw ToolError (path + ": bad PLY format line");
      format = w[1];
    } else if (w[0] == "element") {
      PlyElement e;
      if (w.size () != 3 || !parseCount (w[2], e.count)) throw ToolError (path + ": bad PLY element line " + pcl_multigpu_examples::quoted (line));
      e.name = w[1];
      elements.push_back (e);
    } else if (w[0] == "property") {
      if (elements.empty ()) throw ToolError (path + ": a PLY property before any element");
      PlyProperty p;
      if (w.size () == 5 && w[1] == "list") {
        p.count_size = plyTypeSize (w[2]);
        p.size = plyTypeSize (w[3]);
        p.real = plyTypeReal (w[3]);
        p.name = w[4];
        if (!p.count_size || p.count_size == 8 || !p.size) throw ToolError (path + ": bad PLY list property " + pcl_multigpu_examples::quoted (line));
      } else if (w.size () == 3) {
        p.size = plyTypeSize (w[1]);
        p.real = plyTypeReal (w[1]);
        p.name = w[2];
        if (!p.size) throw ToolError (path + ": bad PLY property type " + pcl_multigpu_examples::quoted (w[1]));
      } else {
        throw ToolError (path + ": bad PLY property line " + pcl_multigpu_examples::quoted (line));
      }
      elements.back ().props.push_back (p);
    } else {
      throw ToolError (path + ": unknown PLY header line " + pcl_multigpu_examples::quoted (w[0]));
    }
  }
  if (!ended) throw ToolError (path + ": the PLY header has no end_header (truncated?)");
  if (format.empty ()) throw ToolError (path + ": the PLY header has no format line");
  const PlyElement* vertex = nullptr;
  for (const auto& e : elements)
    if (e.name == "vertex") vertex = &e;
  if (!vertex) throw ToolError (path + ": the PLY file has no vertex element (faces only?)");
  auto hasProp = [vertex] (const char* n) {
    return std::any_of (vertex->props.begin (), vertex->props.end (), [n] (const PlyProperty& p) { return p.name == n && p.count_size == 0; });
  };
  if (!hasProp ("x") || !hasProp ("y") || !hasProp ("z")) throw ToolError (path + ": the PLY vertices have no x, y, z");
  if (vertex->count == 0) throw ToolError (path + ": the file has no points (0 vertices)");
  if (format == "ascii") {
    std::istringstream is (bytes.substr (pos));
    std::string t;
    auto next = [&] (const PlyElement& e, std::uint64_t rec, bool real) {
      if (!(is >> t))
        throw ToolError (path + ": the header claims " + std::to_string (e.count) + " " + plural (e.name) + ", the file holds " +
                         std::to_string (rec));
      if (real ? !isNumber (t) : !isInteger (t))
        throw ToolError (path + ": " + pcl_multigpu_examples::quoted (t) + " in element " + e.name + " is not " + (real ? "a number" : "a whole number"));
      return t;
    };
    for (const auto& e : elements)
      for (std::uint64_t r = 0; r < e.count; ++r)
        for (const auto& p : e.props) {
          const std::string v = next (e, r, p.count_size ? false : p.real);
          if (p.count_size) {
            long long n = 0;
            std::string why;
            if (!parseStrictInt (v, 0, 1 << 20, n, why)) throw ToolError (path + ": bad list length " + pcl_multigpu_examples::quoted (v) + " in element " + e.name);
            for (long long j = 0; j < n; ++j) next (e, r, p.real);
          }
        }
    if (is >> t) throw ToolError (path + ": holds more data than its header declares (" + pcl_multigpu_examples::quoted (t) + " after the last element)");
  } else {
    const bool big = format == "binary_big_endian";
    const unsigned char* p = reinterpret_cast<const unsigned char*> (bytes.data ()) + pos;
    const unsigned char* const end = reinterpret_cast<const unsigned char*> (bytes.data ()) + bytes.size ();
    for (const auto& e : elements) {
      const bool scalar = std::all_of (e.props.begin (), e.props.end (), [] (const PlyProperty& q) { return q.count_size == 0; });
      auto shortBy = [&] (std::uint64_t rec) {
        return ToolError (path + ": the header claims " + std::to_string (e.count) + " " + plural (e.name) +
                          ", the file holds " + std::to_string (rec) + " (truncated)");
      };
      if (scalar) {
        std::uint64_t stride = 0;
        for (const auto& q : e.props) stride += static_cast<std::uint64_t> (q.size);
        const std::uint64_t have = static_cast<std::uint64_t> (end - p);
        if (stride && have < stride * e.count) throw shortBy (have / stride);
        p += stride * e.count;
        continue;
      }
      for (std::uint64_t r = 0; r < e.count; ++r)
        for (const auto& q : e.props) {
          if (!q.count_size) {
            if (end - p < q.size) throw shortBy (r);
            p += q.size;
            continue;
          }
          if (end - p < q.count_size) throw shortBy (r);
          const std::uint64_t n = plyCount (p, q.count_size, big);
          p += q.count_size;
          if (n > (std::uint64_t (1) << 24) || static_cast<std::uint64_t> (end - p) < n * static_cast<std::uint64_t> (q.size)) throw shortBy (r);
          p += n * q.size;
        }
    }
    // A trailing newline is tolerated (some writers add one); any other byte is data the header does not declare.
    for (; p < end; ++p)
      if (*p != '\n' && *p != '\r') throw ToolError (path + ": holds more data than its header declares");
  }
}

/** \brief A cloud of x y z [nx ny nz] per line (blank lines and # comments skipped). */
inline void
readXyz (const std::string& path, const std::string& bytes, pcl::PCLPointCloud2& blob)
{
  std::istringstream in (bytes);
  std::string line;
  std::size_t line_no = 0, cols = 0;
  std::vector<float> v;
  while (std::getline (in, line)) {
    ++line_no;
    const std::size_t hash = line.find ('#');
    if (hash != std::string::npos) line.resize (hash);
    const std::vector<std::string> w = splitWords (line);
    if (w.empty ()) continue;
    if (w.size () != 3 && w.size () != 6)
      throw ToolError (path + ": line " + std::to_string (line_no) + " has " + std::to_string (w.size ()) + " values, want x y z or x y z nx ny nz");
    if (cols && w.size () != cols) throw ToolError (path + ": line " + std::to_string (line_no) + " has " + std::to_string (w.size ()) + " values, the lines before " + std::to_string (cols));
    cols = w.size ();
    for (const auto& t : w) {
      if (!isNumber (t)) throw ToolError (path + ": line " + std::to_string (line_no) + ": " + pcl_multigpu_examples::quoted (t) + " is not a number");
      v.push_back (std::strtof (t.c_str (), nullptr));
    }
  }
  if (!cols) throw ToolError (path + ": the file has no points");
  const std::size_t n = v.size () / cols;
  // Six columns are read as x y z nx ny nz; a file of x y z r g b has six too, and its colours would be
  // taken for normals without a word: the columns must be unit vectors (or 0 0 0, no normal).
  if (cols == 6)
    for (std::size_t i = 0; i < n; ++i) {
      const float* r = &v[6 * i + 3];
      const double len = std::sqrt (double (r[0]) * r[0] + double (r[1]) * r[1] + double (r[2]) * r[2]);
      if (std::isfinite (len) && len != 0.0 && std::fabs (len - 1.0) > 1e-2)
        throw ToolError (path + ": point " + std::to_string (i) + "'s columns 4-6 are no unit normal (length " + std::to_string (len) +
                         "): the tools read x y z or x y z nx ny nz, not colours");
    }
  if (cols == 3) {
    pcl::PointCloud<pcl::PointXYZ> c;
    c.resize (n);
    for (std::size_t i = 0; i < n; ++i) c[i] = pcl::PointXYZ (v[3 * i], v[3 * i + 1], v[3 * i + 2]);
    pcl::toPCLPointCloud2 (c, blob);
  } else {
    pcl::PointCloud<pcl::PointNormal> c;
    c.resize (n);
    for (std::size_t i = 0; i < n; ++i) {
      const float* r = &v[6 * i];
      c[i].x = r[0], c[i].y = r[1], c[i].z = r[2];
      c[i].normal_x = r[3], c[i].normal_y = r[4], c[i].normal_z = r[5];
      c[i].curvature = 0.f;
    }
    pcl::toPCLPointCloud2 (c, blob);
  }
}

/** \brief The vertices of an OFF mesh ([C][N]OFF; faces are checked for presence, not used). */
inline void
readOff (const std::string& path, const std::string& bytes, pcl::PCLPointCloud2& blob)
{
  std::istringstream in (bytes);
  std::vector<std::string> tokens_line;
  std::string line;
  // The next non-blank, non-comment line's words.
  auto nextLine = [&] (std::vector<std::string>& w) {
    while (std::getline (in, line)) {
      const std::size_t hash = line.find ('#');
      if (hash != std::string::npos) line.resize (hash);
      w = splitWords (line);
      if (!w.empty ()) return true;
    }
    return false;
  };
  std::vector<std::string> w;
  if (!nextLine (w)) throw ToolError (path + ": the file is empty");
  const std::string magic = w[0];
  if (magic != "OFF" && magic != "COFF" && magic != "NOFF" && magic != "CNOFF" && magic != "NCOFF") throw ToolError (path + ": not an OFF file");
  const bool with_normals = magic.find ('N') != std::string::npos;
  w.erase (w.begin ());
  if (w.empty () && !nextLine (w)) throw ToolError (path + ": the OFF header has no counts");
  std::uint64_t nv = 0, nf = 0;
  if (w.size () < 2 || !parseCount (w[0], nv) || !parseCount (w[1], nf)) throw ToolError (path + ": bad OFF counts line");
  if (nv == 0) throw ToolError (path + ": the file has no points (0 vertices)");
  pcl::PointCloud<pcl::PointNormal> c;
  c.reserve (nv);
  for (std::uint64_t i = 0; i < nv; ++i) {
    if (!nextLine (w)) throw ToolError (path + ": the header claims " + std::to_string (nv) + " vertices, the file holds " + std::to_string (i));
    if (w.size () < (with_normals ? 6u : 3u)) throw ToolError (path + ": vertex " + std::to_string (i) + " has too few values");
    for (const auto& t : w)
      if (!isNumber (t)) throw ToolError (path + ": vertex " + std::to_string (i) + ": " + pcl_multigpu_examples::quoted (t) + " is not a number");
    pcl::PointNormal p;
    p.x = std::strtof (w[0].c_str (), nullptr), p.y = std::strtof (w[1].c_str (), nullptr), p.z = std::strtof (w[2].c_str (), nullptr);
    p.normal_x = with_normals ? std::strtof (w[3].c_str (), nullptr) : 0.f;
    p.normal_y = with_normals ? std::strtof (w[4].c_str (), nullptr) : 0.f;
    p.normal_z = with_normals ? std::strtof (w[5].c_str (), nullptr) : 0.f;
    p.curvature = 0.f;
    c.push_back (p);
  }
  for (std::uint64_t f = 0; f < nf; ++f) {
    if (!nextLine (w)) throw ToolError (path + ": the header claims " + std::to_string (nf) + " faces, the file holds " + std::to_string (f));
    long long m = 0;
    std::string why;
    if (!parseStrictInt (w[0], 0, 1 << 20, m, why) || w.size () < static_cast<std::size_t> (m) + 1) throw ToolError (path + ": bad face " + std::to_string (f));
  }
  if (with_normals) pcl::toPCLPointCloud2 (c, blob);
  else {
    pcl::PointCloud<pcl::PointXYZ> xyz;
    pcl::copyPointCloud (c, xyz);
    pcl::toPCLPointCloud2 (xyz, blob);
  }
}

} // namespace detail

/** \brief The extension of \a path, lower case, with its dot ("" when none). */
inline std::string
extensionOf (const std::string& path)
{
  const std::size_t slash = path.find_last_of ('/'), dot = path.find_last_of ('.');
  if (dot == std::string::npos || (slash != std::string::npos && dot < slash)) return "";
  return detail::lower (path.substr (dot));
}

/** \brief The field called \a name, or null. */
inline const pcl::PCLPointField*
fieldNamed (const pcl::PCLPointCloud2& blob, const std::string& name)
{
  for (const auto& f : blob.fields)
    if (f.name == name) return &f;
  return nullptr;
}

/** \brief The first value of field \a f of point \a i, whatever its type. */
inline double
fieldValue (const pcl::PCLPointCloud2& blob, std::size_t i, const pcl::PCLPointField& f)
{
  const std::uint8_t* p = &blob.data[i * blob.point_step + f.offset];
  auto get = [p] (auto v) {
    std::memcpy (&v, p, sizeof (v));
    return static_cast<double> (v);
  };
  switch (f.datatype) {
  case pcl::PCLPointField::INT8: return get (std::int8_t ());
  case pcl::PCLPointField::UINT8: return get (std::uint8_t ());
  case pcl::PCLPointField::INT16: return get (std::int16_t ());
  case pcl::PCLPointField::UINT16: return get (std::uint16_t ());
  case pcl::PCLPointField::INT32: return get (std::int32_t ());
  case pcl::PCLPointField::UINT32: return get (std::uint32_t ());
  case pcl::PCLPointField::FLOAT64: return get (double ());
  default: return get (float ());
  }
}

/** \brief Sets the first value of field \a f of point \a i in its own type (whole-number fields: rounded and
 *  clamped to the type's range; NaN gives 0 there). */
inline void
setFieldValue (pcl::PCLPointCloud2& blob, std::size_t i, const pcl::PCLPointField& f, double v)
{
  std::uint8_t* p = &blob.data[i * blob.point_step + f.offset];
  auto put = [p, v] (auto t) {
    using T = decltype (t);
    if constexpr (std::is_integral<T>::value) {
      const double r = std::isnan (v) ? 0.0 : std::round (v);
      t = r <= static_cast<double> (std::numeric_limits<T>::lowest ()) ? std::numeric_limits<T>::lowest ()
          : r >= static_cast<double> (std::numeric_limits<T>::max ()) ? std::numeric_limits<T>::max ()
                                                                      : static_cast<T> (r);
    } else {
      t = static_cast<T> (v);
    }
    std::memcpy (p, &t, sizeof (t));
  };
  switch (f.datatype) {
  case pcl::PCLPointField::INT8: put (std::int8_t ()); break;
  case pcl::PCLPointField::UINT8: put (std::uint8_t ()); break;
  case pcl::PCLPointField::INT16: put (std::int16_t ()); break;
  case pcl::PCLPointField::UINT16: put (std::uint16_t ()); break;
  case pcl::PCLPointField::INT32: put (std::int32_t ()); break;
  case pcl::PCLPointField::UINT32: put (std::uint32_t ()); break;
  case pcl::PCLPointField::FLOAT64: put (double ()); break;
  default: put (float ()); break;
  }
}

/** \brief A cloud as read: every field (`blob`), its finite points, their indices in the file, and the
 *  file's normals for them when it has normal_x / normal_y / normal_z. */
struct InputCloud
{
  std::string path;
  pcl::PCLPointCloud2 blob;
  pcl::PointCloud<pcl::PointXYZ>::Ptr all;    ///< every point, NaN included, in the file's order
  pcl::PointCloud<pcl::PointXYZ>::Ptr finite; ///< the finite points
  pcl::PointCloud<pcl::Normal>::Ptr normals;  ///< the file's normals of the finite points, or null
  std::vector<int> kept;                      ///< index in the file of each finite point
};

/** \brief Refuses what is not a readable regular file, before anything opens it: a directory or a FIFO
 *  would make a reader fail late or block for ever. */
inline void
checkInputPath (const std::string& path)
{
  struct stat st;
  if (stat (path.c_str (), &st) != 0) throw ToolError ("cannot read " + path + ": " + std::strerror (errno));
  if (S_ISDIR (st.st_mode)) throw ToolError ("cannot read " + path + ": it is a directory");
  if (!S_ISREG (st.st_mode)) throw ToolError ("cannot read " + path + ": not a regular file");
  if (access (path.c_str (), R_OK) != 0) throw ToolError ("cannot read " + path + ": " + std::strerror (errno));
  if (st.st_size == 0) throw ToolError (path + ": the file is empty");
}

/** \brief Reads and checks a cloud file (see inputFormats()). Throws ToolError with one line naming the
 *  file and what is wrong: missing, a directory, not a regular file, malformed, truncated, no points, or
 *  no finite point. */
inline InputCloud
loadCloud (const std::string& path)
{
  checkInputPath (path);
  const std::string ext = extensionOf (path);
  if (ext != ".pcd" && ext != ".ply" && ext != ".xyz" && ext != ".off")
    throw ToolError ("cannot read " + path + ": unknown format " + pcl_multigpu_examples::quoted (ext) + " (reads " + inputFormats () + ")");
  InputCloud in;
  in.path = path;
  const std::string bytes = detail::readAll (path);
  if (ext == ".xyz") detail::readXyz (path, bytes, in.blob);
  else if (ext == ".off") detail::readOff (path, bytes, in.blob);
  else {
    if (ext == ".pcd") detail::checkPcd (path, bytes);
    else detail::checkPly (path, bytes);
    detail::QuietPcl quiet;
    const int rc = ext == ".pcd" ? pcl::io::loadPCDFile (path, in.blob) : pcl::io::loadPLYFile (path, in.blob);
    if (rc < 0) throw ToolError (path + ": PCL's " + (ext == ".pcd" ? "PCD" : "PLY") + " reader refused the file (malformed)");
  }
  const pcl::PCLPointField *fx = fieldNamed (in.blob, "x"), *fy = fieldNamed (in.blob, "y"), *fz = fieldNamed (in.blob, "z");
  if (!fx || !fy || !fz) throw ToolError (path + ": the cloud has no x, y, z fields");
  for (const auto* f : {fx, fy, fz})
    if (f->count > 1) throw ToolError (path + ": the field " + f->name + " holds " + std::to_string (f->count) + " values a point, want 1");
  const std::size_t n = static_cast<std::size_t> (in.blob.width) * in.blob.height;
  if (n == 0 || in.blob.data.size () < n * in.blob.point_step) throw ToolError (path + ": the file has no points");
  if (n > static_cast<std::size_t> (std::numeric_limits<int>::max ())) throw ToolError (path + ": more than 2^31 points");
  // Read field by field in the file's own types (PCL's fromPCLPointCloud2 would copy a double x's bytes into
  // a float).
  in.all.reset (new pcl::PointCloud<pcl::PointXYZ>);
  in.all->resize (n);
  in.finite.reset (new pcl::PointCloud<pcl::PointXYZ>);
  for (std::size_t i = 0; i < n; ++i) {
    pcl::PointXYZ& p = (*in.all)[i];
    p.x = static_cast<float> (fieldValue (in.blob, i, *fx));
    p.y = static_cast<float> (fieldValue (in.blob, i, *fy));
    p.z = static_cast<float> (fieldValue (in.blob, i, *fz));
    if (std::isfinite (p.x) && std::isfinite (p.y) && std::isfinite (p.z)) {
      in.finite->push_back (p);
      in.kept.push_back (static_cast<int> (i));
    }
  }
  in.all->is_dense = in.finite->size () == n;
  if (in.finite->empty ()) throw ToolError (path + ": no point of the " + std::to_string (n) + " has finite x, y, z (all NaN or infinite)");
  const pcl::PCLPointField *nx = fieldNamed (in.blob, "normal_x"), *ny = fieldNamed (in.blob, "normal_y"), *nz = fieldNamed (in.blob, "normal_z");
  if (nx && ny && nz) {
    in.normals.reset (new pcl::PointCloud<pcl::Normal>);
    for (const int i : in.kept) {
      const std::size_t j = static_cast<std::size_t> (i);
      in.normals->push_back (pcl::Normal (static_cast<float> (fieldValue (in.blob, j, *nx)), static_cast<float> (fieldValue (in.blob, j, *ny)),
                                          static_cast<float> (fieldValue (in.blob, j, *nz))));
    }
  }
  return in;
}

/** \brief Points [begin, end) of n of a binary PCD, read from their own byte range (a share of the file:
 *  each rank of a job reads its own, issue 29), checked as loadCloud() checks the file's header and length;
 *  total gets the file's points. False (nothing read) when the file is not a binary PCD: the caller reads
 *  it whole. Throws ToolError as loadCloud() does. */
inline bool
readPcdShare (const std::string& path, std::uint64_t rank, std::uint64_t ranks, pcl::PointCloud<pcl::PointXYZ>& out, std::size_t& total)
{
  checkInputPath (path);
  if (extensionOf (path) != ".pcd") return false;
  struct stat st;
  if (stat (path.c_str (), &st) != 0) throw ToolError ("cannot read " + path + ": " + std::strerror (errno));
  const std::uint64_t size = static_cast<std::uint64_t> (st.st_size);
  const int fd = open (path.c_str (), O_RDONLY);
  if (fd < 0) throw ToolError ("cannot read " + path + ": " + std::strerror (errno));
  struct Closer
  {
    int fd;
    ~Closer () { close (fd); }
  } closer{fd};
  auto readAt = [&] (char* to, std::uint64_t bytes, std::uint64_t at) {
    for (std::uint64_t done = 0; done < bytes;) {
      const ssize_t r = pread (fd, to + done, static_cast<std::size_t> (std::min<std::uint64_t> (bytes - done, std::uint64_t (1) << 30)),
                               static_cast<off_t> (at + done));
      if (r < 0 && errno == EINTR) continue;
      if (r <= 0) throw ToolError ("cannot read " + path + ": " + (r < 0 ? std::strerror (errno) : "the file is shorter than its header says"));
      done += static_cast<std::uint64_t> (r);
    }
  };
  // The header: the lines up to DATA, within the file's first MB (a longer header: read whole).
  std::string head (static_cast<std::size_t> (std::min<std::uint64_t> (size, std::uint64_t (1) << 20)), '\0');
  readAt (&head[0], head.size (), 0);
  const std::size_t data_line = head.find ("\nDATA ");
  if (data_line == std::string::npos || head.find ('\n', data_line + 1) == std::string::npos) return false;
  const std::size_t data_at = head.find ('\n', data_line + 1) + 1;
  if (detail::lower (detail::splitWords (head.substr (data_line + 1, data_at - data_line - 2)).back ()) != "binary") return false;
  head.resize (data_at);
  detail::checkPcd (path, head, size);
  pcl::PCLPointCloud2 blob;
  Eigen::Vector4f origin;
  Eigen::Quaternionf orientation;
  int version = 0, type = 0;
  unsigned int data_idx = 0;
  {
    detail::QuietPcl quiet;
    if (pcl::PCDReader ().readHeader (path, blob, origin, orientation, version, type, data_idx) < 0 || type != 1 || data_idx != data_at)
      throw ToolError (path + ": PCL's PCD reader refused the header (malformed)");
  }
  const pcl::PCLPointField *fx = fieldNamed (blob, "x"), *fy = fieldNamed (blob, "y"), *fz = fieldNamed (blob, "z");
  if (!fx || !fy || !fz) throw ToolError (path + ": the cloud has no x, y, z fields");
  const std::uint64_t n = static_cast<std::uint64_t> (blob.width) * blob.height;
  if (n == 0) throw ToolError (path + ": the file has no points");
  if (n > static_cast<std::uint64_t> (std::numeric_limits<int>::max ())) throw ToolError (path + ": more than 2^31 points");
  total = static_cast<std::size_t> (n);
  const std::uint64_t b = n * rank / ranks, e = n * (rank + 1) / ranks;
  blob.width = static_cast<std::uint32_t> (e - b);
  blob.height = 1;
  blob.data.resize (static_cast<std::size_t> ((e - b) * blob.point_step));
  if (e > b) readAt (reinterpret_cast<char*> (blob.data.data ()), (e - b) * blob.point_step, data_at + b * blob.point_step);
  out.resize (static_cast<std::size_t> (e - b));
  for (std::int64_t i = 0; i < static_cast<std::int64_t> (e - b); ++i) {
    pcl::PointXYZ& p = out[static_cast<std::size_t> (i)];
    p.x = static_cast<float> (fieldValue (blob, static_cast<std::size_t> (i), *fx));
    p.y = static_cast<float> (fieldValue (blob, static_cast<std::size_t> (i), *fy));
    p.z = static_cast<float> (fieldValue (blob, static_cast<std::size_t> (i), *fz));
  }
  return true;
}

// ---------------------------------------------------------------------------------------------------
// Writing

namespace detail {

/** \brief The temporary output being written, for the signal handler (a fixed buffer: the handler may only
 *  call async-signal-safe functions, so no std::string). */
inline char*
pendingTemp ()
{
  static char path[4096] = {0};
  return path;
}

inline void
onFatalSignal (int sig)
{
  char* p = pendingTemp ();
  if (p[0]) unlink (p);
  signal (sig, SIG_DFL);
  raise (sig);
}

/** \brief Blocks SIGINT, SIGTERM and SIGHUP while alive, so that the pending temporary name and the file
 *  it names change together. */
class SignalBlock
{
public:
  SignalBlock ()
  {
    sigset_t s;
    sigemptyset (&s);
    sigaddset (&s, SIGINT);
    sigaddset (&s, SIGTERM);
    sigaddset (&s, SIGHUP);
    sigprocmask (SIG_BLOCK, &s, &old_);
  }
  ~SignalBlock () { sigprocmask (SIG_SETMASK, &old_, nullptr); }

private:
  sigset_t old_;
};

} // namespace detail

/** \brief Sets up what the writes rely on: SIGXFSZ ignored (a file size limit then fails the write with
 *  EFBIG, which is reported, instead of killing the tool mid-write), and SIGINT / SIGTERM / SIGHUP remove
 *  the temporary output before the tool dies of them. Call first thing in main(). */
inline void
installSignalHandlers ()
{
  signal (SIGXFSZ, SIG_IGN);
  struct sigaction sa;
  std::memset (&sa, 0, sizeof (sa));
  sa.sa_handler = detail::onFatalSignal;
  sigemptyset (&sa.sa_mask);
  for (int s : {SIGINT, SIGTERM, SIGHUP}) sigaction (s, &sa, nullptr);
}

/** \brief The folder of \a path ("." when it has none). */
inline std::string
folderOf (const std::string& path)
{
  const std::size_t slash = path.find_last_of ('/');
  if (slash == std::string::npos) return ".";
  return slash == 0 ? "/" : path.substr (0, slash);
}

/** \brief Refuses an output that cannot be written, before any work is done: an unknown extension, a
 *  folder that does not exist or cannot be written, a directory or a non-regular file under the name. */
inline void
checkOutputPath (const std::string& path, const std::vector<std::string>& exts)
{
  const std::string ext = extensionOf (path);
  if (std::find (exts.begin (), exts.end (), ext) == exts.end ()) {
    std::string list;
    for (const auto& e : exts) list += (list.empty () ? "" : " or ") + e;
    throw ToolError ("cannot write " + path + ": the output must be " + list);
  }
  struct stat st;
  if (stat (path.c_str (), &st) == 0) {
    if (S_ISDIR (st.st_mode)) throw ToolError ("cannot write " + path + ": it is a directory");
    if (!S_ISREG (st.st_mode)) throw ToolError ("cannot write " + path + ": not a regular file");
    if (access (path.c_str (), W_OK) != 0) throw ToolError ("cannot write " + path + ": " + std::strerror (errno));
  }
  const std::string dir = folderOf (path);
  if (stat (dir.c_str (), &st) != 0) throw ToolError ("cannot write " + path + ": folder " + dir + ": " + std::strerror (errno));
  if (!S_ISDIR (st.st_mode)) throw ToolError ("cannot write " + path + ": " + dir + " is not a folder");
  if (access (dir.c_str (), W_OK | X_OK) != 0) throw ToolError ("cannot write " + path + ": folder " + dir + ": " + std::strerror (errno));
}

/** \brief A file written whole or not at all: the bytes go to a temporary file in the output's folder,
 *  each write checked; commit() flushes it to the disk and renames it over the output. Until then, and on
 *  any failure, exception or SIGINT / SIGTERM, the temporary file is removed and the output (which may be
 *  the input) is left as it was. */
class AtomicFile
{
public:
  /** \brief Creates the temporary file next to \a path. */
  explicit AtomicFile (const std::string& path) : path_ (path)
  {
    // Through a symbolic link, the file it points at is replaced (not the link).
    char* real = realpath (path.c_str (), nullptr);
    if (real) {
      target_ = real;
      std::free (real);
    } else {
      target_ = path;
    }
    const std::string dir = folderOf (target_);
    const std::size_t slash = target_.find_last_of ('/');
    const std::string base = slash == std::string::npos ? target_ : target_.substr (slash + 1);
    const std::string tmpl = dir + "/." + base + ".tmp.XXXXXX";
    if (tmpl.size () + 1 > 4096) throw ToolError ("cannot write " + path + ": the path is too long");
    detail::SignalBlock block;
    char* buf = detail::pendingTemp ();
    std::memcpy (buf, tmpl.c_str (), tmpl.size () + 1);
    fd_ = mkstemp (buf);
    if (fd_ < 0) {
      const int e = errno;
      buf[0] = '\0';
      throw ToolError ("cannot write " + path + ": " + std::strerror (e));
    }
    temp_ = buf;
  }

  AtomicFile (const AtomicFile&) = delete;
  AtomicFile& operator= (const AtomicFile&) = delete;

  ~AtomicFile () { discard (); }

  /** \brief Appends \a n bytes; throws ToolError (with the system's reason: disk full, file too large) on a
   *  failed or short write. */
  void
  write (const void* data, std::size_t n)
  {
    const char* p = static_cast<const char*> (data);
    while (n > 0) {
      const ssize_t w = ::write (fd_, p, std::min<std::size_t> (n, std::size_t (1) << 30));
      if (w < 0 && errno == EINTR) continue;
      if (w <= 0) fail (w < 0 ? errno : ENOSPC);
      p += w;
      n -= static_cast<std::size_t> (w);
      written_ += static_cast<std::uint64_t> (w);
    }
  }

  void write (const std::string& s) { write (s.data (), s.size ()); }

  /** \brief Flushes the file to the disk, checks its size, and renames it over the output. */
  void
  commit ()
  {
    if (fsync (fd_) != 0) fail (errno);
    struct stat st;
    if (fstat (fd_, &st) != 0) fail (errno);
    if (static_cast<std::uint64_t> (st.st_size) != written_) fail (EIO);
    // An output that replaces a file keeps its permissions; a new one gets 0666 less the umask (mkstemp
    // made it 0600).
    struct stat old;
    mode_t mode;
    if (stat (target_.c_str (), &old) == 0) mode = old.st_mode & 07777;
    else {
      const mode_t mask = umask (0);
      umask (mask);
      mode = 0666 & ~mask;
    }
    if (fchmod (fd_, mode) != 0) fail (errno);
    if (close (fd_) != 0) {
      fd_ = -1;
      fail (errno);
    }
    fd_ = -1;
    {
      detail::SignalBlock block;
      if (rename (temp_.c_str (), target_.c_str ()) != 0) {
        const int e = errno;
        unlink (temp_.c_str ());
        detail::pendingTemp ()[0] = '\0';
        temp_.clear ();
        throw ToolError ("cannot write " + path_ + ": " + std::strerror (e));
      }
      detail::pendingTemp ()[0] = '\0';
      temp_.clear ();
    }
    // The rename itself to the disk: without it a crash could bring the old name back.
    const int dfd = open (folderOf (target_).c_str (), O_RDONLY | O_DIRECTORY);
    if (dfd >= 0) {
      fsync (dfd);
      close (dfd);
    }
  }

private:
  [[noreturn]] void
  fail (int err)
  {
    discard ();
    throw ToolError ("cannot write " + path_ + ": " + std::strerror (err) + " (the previous file, if any, is unchanged)");
  }

  void
  discard ()
  {
    if (fd_ >= 0) close (fd_);
    fd_ = -1;
    if (!temp_.empty ()) {
      detail::SignalBlock block;
      unlink (temp_.c_str ());
      detail::pendingTemp ()[0] = '\0';
      temp_.clear ();
    }
  }

  std::string path_, target_, temp_;
  int fd_ = -1;
  std::uint64_t written_ = 0;
};

namespace detail {

inline const char*
pcdType (std::uint8_t t)
{
  switch (t) {
  case pcl::PCLPointField::INT8:
  case pcl::PCLPointField::INT16:
  case pcl::PCLPointField::INT32:
    return "I";
  case pcl::PCLPointField::UINT8:
  case pcl::PCLPointField::UINT16:
  case pcl::PCLPointField::UINT32:
    return "U";
  default:
    return "F";
  }
}

inline const char*
plyType (std::uint8_t t)
{
  switch (t) {
  case pcl::PCLPointField::INT8: return "char";
  case pcl::PCLPointField::UINT8: return "uchar";
  case pcl::PCLPointField::INT16: return "short";
  case pcl::PCLPointField::UINT16: return "ushort";
  case pcl::PCLPointField::INT32: return "int";
  case pcl::PCLPointField::UINT32: return "uint";
  case pcl::PCLPointField::FLOAT64: return "double";
  default: return "float";
  }
}

/** \brief The fields to write, in offset order, without PCL's padding ("_") fields. */
inline std::vector<pcl::PCLPointField>
realFields (const pcl::PCLPointCloud2& blob)
{
  std::vector<pcl::PCLPointField> f;
  for (const auto& x : blob.fields)
    if (x.name != "_" && !x.name.empty ()) f.push_back (x);
  std::sort (f.begin (), f.end (), [] (const pcl::PCLPointField& a, const pcl::PCLPointField& b) { return a.offset < b.offset; });
  return f;
}

} // namespace detail

/** \brief Writes \a blob as a binary PCD (or PLY, by \a path's extension) through AtomicFile. Only the real
 *  fields are written, packed; rgb / rgba become PLY's red, green, blue (alpha) bytes. */
inline void
saveCloud (const std::string& path, const pcl::PCLPointCloud2& blob)
{
  const std::vector<pcl::PCLPointField> fields = detail::realFields (blob);
  const std::size_t n = static_cast<std::size_t> (blob.width) * blob.height;
  const bool ply = extensionOf (path) == ".ply";
  std::ostringstream h;
  std::size_t packed = 0;
  // Per field: the bytes it takes in the output.
  std::vector<std::size_t> out_size;
  for (const auto& f : fields) {
    const std::size_t sz = pcl::getFieldSize (f.datatype) * std::max<std::uint32_t> (1, f.count);
    const bool colour = ply && (f.name == "rgb" || f.name == "rgba") && pcl::getFieldSize (f.datatype) == 4 && f.count == 1;
    out_size.push_back (colour ? (f.name == "rgba" ? 4 : 3) : sz);
    packed += out_size.back ();
  }
  if (ply) {
    h << "ply\nformat binary_little_endian 1.0\ncomment written by " << toolName () << "\nelement vertex " << n << "\n";
    for (const auto& f : fields) {
      if ((f.name == "rgb" || f.name == "rgba") && pcl::getFieldSize (f.datatype) == 4 && f.count == 1) {
        h << "property uchar red\nproperty uchar green\nproperty uchar blue\n";
        if (f.name == "rgba") h << "property uchar alpha\n";
      } else if (f.count <= 1) {
        h << "property " << detail::plyType (f.datatype) << " " << f.name << "\n";
      } else {
        for (std::uint32_t c = 0; c < f.count; ++c) h << "property " << detail::plyType (f.datatype) << " " << f.name << "_" << c << "\n";
      }
    }
    h << "end_header\n";
  } else {
    h << "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS";
    for (const auto& f : fields) h << " " << f.name;
    h << "\nSIZE";
    for (const auto& f : fields) h << " " << pcl::getFieldSize (f.datatype);
    h << "\nTYPE";
    for (const auto& f : fields) h << " " << detail::pcdType (f.datatype);
    h << "\nCOUNT";
    for (const auto& f : fields) h << " " << std::max<std::uint32_t> (1, f.count);
    h << "\nWIDTH " << blob.width << "\nHEIGHT " << blob.height << "\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS " << n << "\nDATA binary\n";
  }
  AtomicFile out (path);
  out.write (h.str ());
  // Packed in chunks, so a big cloud never needs a second copy in memory.
  const std::size_t chunk = std::max<std::size_t> (1, (std::size_t (8) << 20) / std::max<std::size_t> (1, packed));
  std::vector<std::uint8_t> buf;
  for (std::size_t i0 = 0; i0 < n; i0 += chunk) {
    const std::size_t i1 = std::min (n, i0 + chunk);
    buf.resize ((i1 - i0) * packed);
    std::uint8_t* o = buf.data ();
    for (std::size_t i = i0; i < i1; ++i) {
      const std::uint8_t* p = &blob.data[i * blob.point_step];
      for (std::size_t k = 0; k < fields.size (); ++k) {
        const auto& f = fields[k];
        if (ply && out_size[k] != pcl::getFieldSize (f.datatype) * std::max<std::uint32_t> (1, f.count)) {
          std::uint32_t rgba;
          std::memcpy (&rgba, p + f.offset, 4);
          o[0] = static_cast<std::uint8_t> (rgba >> 16);
          o[1] = static_cast<std::uint8_t> (rgba >> 8);
          o[2] = static_cast<std::uint8_t> (rgba);
          if (out_size[k] == 4) o[3] = static_cast<std::uint8_t> (rgba >> 24);
        } else {
          std::memcpy (o, p + f.offset, out_size[k]);
        }
        o += out_size[k];
      }
    }
    out.write (buf.data (), buf.size ());
  }
  out.commit ();
}

/** \brief As saveCloud (blob), from a typed cloud. */
template <typename PointT>
void
saveCloud (const std::string& path, const pcl::PointCloud<PointT>& cloud)
{
  pcl::PCLPointCloud2 blob;
  pcl::toPCLPointCloud2 (cloud, blob);
  saveCloud (path, blob);
}

/** \brief Writes \a text to \a path through AtomicFile. */
inline void
saveText (const std::string& path, const std::string& text)
{
  AtomicFile out (path);
  out.write (text);
  out.commit ();
}

} // namespace pcl_multigpu_examples
