/** \file tool_args.h
 *  \brief The command-line parser every tool shares: strict numbers, unknown flags rejected, one-line
 *  errors on stderr.
 *
 *  pcl::console::parse_argument returns silently on a bad number ("-k abc" leaves k at its default, "-k
 *  1e9" reads 1), and ignores flags it does not know, so each tool went on with values nobody asked for.
 *  This parser takes the whole token or nothing, checks each value against its range, and says in one
 *  line what was wrong, with the hint to ask for the help. */
#pragma once

#include <algorithm>
#include <cctype>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <limits>
#include <map>
#include <memory>
#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include <pcl/console/parse.h>
#include <pcl/console/print.h>

namespace pcl_multigpu_examples {

/** \brief What the tools throw for a bad command line, a bad file or a failed write: main() prints it as one
 *  line on stderr and exits 1. */
class ToolError : public std::runtime_error
{
public:
  explicit ToolError (const std::string& what) : std::runtime_error (what) {}
};

/** \brief A bad command line: printed with the hint to ask for the help. */
class UsageError : public ToolError
{
public:
  explicit UsageError (const std::string& what) : ToolError (what) {}
};

/** \brief The tool's name as the user typed it, for the error lines (set by ArgParser). */
inline std::string&
toolName ()
{
  static std::string name = "pcl_mg";
  return name;
}

/** \brief The synopsis of the tool that runs (set by ArgParser, for the command-line errors). */
inline std::string&
toolSynopsis ()
{
  static std::string s;
  return s;
}

/** \brief Print one error line, "tool: message", on stderr (pcl::console::print_error: red on a terminal).
 *  The promise is one line per error: newlines in the message (messages from the engine can hold several)
 *  become spaces, and other control bytes (a binary file's header quoted back) become '?'. */
inline void
printErrorLine (const std::string& msg)
{
  std::string m = msg;
  while (!m.empty () && (m.back () == '\n' || m.back () == ' ' || m.back () == '\r')) m.pop_back ();
  for (char& c : m) {
    const unsigned char u = static_cast<unsigned char> (c);
    if (c == '\n' || c == '\r' || c == '\t') c = ' ';
    else if (u < 0x20 || u == 0x7f) c = '?';
  }
  std::fflush (stdout);
  pcl::console::print_error ("%s: %s\n", toolName ().c_str (), m.c_str ());
  std::fflush (stderr);
}

/** \brief \a s quoted for a message: at most 40 characters of it, control bytes (a binary file's, a NUL
 *  among them, which would end the message early) as '?'. */
inline std::string
quoted (const std::string& s)
{
  std::string q = s.size () > 40 ? s.substr (0, 37) + "..." : s;
  for (char& c : q)
    if (static_cast<unsigned char> (c) < 0x20 || c == 0x7f) c = '?';
  return "'" + q + "'";
}

/** \brief Parse a whole token as a signed integer in [lo, hi]; false (with `why`) otherwise. */
inline bool
parseStrictInt (const std::string& s, long long lo, long long hi, long long& v, std::string& why)
{
  errno = 0;
  char* end = nullptr;
  const bool blank = s.empty () || std::isspace (static_cast<unsigned char> (s[0]));
  const long long x = blank ? 0 : std::strtoll (s.c_str (), &end, 10);
  if (blank || end == s.c_str () || *end != '\0') {
    why = "is not a whole number";
    return false;
  }
  if (errno == ERANGE || x < lo || x > hi) {
    why = "is out of range";
    return false;
  }
  v = x;
  return true;
}

/** \brief Parse a whole token as a real number; NaN is refused, infinities only when `allow_inf`. */
inline bool
parseStrictDouble (const std::string& s, bool allow_inf, double& v, std::string& why)
{
  errno = 0;
  char* end = nullptr;
  const bool blank = s.empty () || std::isspace (static_cast<unsigned char> (s[0]));
  const double x = blank ? 0.0 : std::strtod (s.c_str (), &end);
  if (blank || end == s.c_str () || *end != '\0' || std::isnan (x)) {
    why = "is not a number";
    return false;
  }
  if ((std::isinf (x) && !allow_inf) || (errno == ERANGE && std::isinf (x) && !allow_inf)) {
    why = "is out of range";
    return false;
  }
  v = x;
  return true;
}

/** \brief Parse "a,b,c,..." as exactly `n` finite reals. */
inline bool
parseRealList (const std::string& s, std::size_t n, std::vector<double>& out)
{
  out.clear ();
  std::size_t start = 0;
  while (true) {
    const std::size_t comma = s.find (',', start);
    const std::string tok = s.substr (start, comma == std::string::npos ? std::string::npos : comma - start);
    double v;
    std::string why;
    if (!parseStrictDouble (tok, false, v, why)) return false;
    out.push_back (v);
    if (comma == std::string::npos) break;
    start = comma + 1;
  }
  return out.size () == n;
}

/** \brief A command line of flags (each given at most once) and positional file names.
 *
 *  Flags are declared with their range before parse(); parse() throws ToolError, whose text already names
 *  the flag and the value. A token that starts with '-' is a flag unless it is the value of the flag before
 *  it, so a negative value ("-mu -0.64") is read as a value. */
class ArgParser
{
public:
  /** \brief \a help: the complete -h text (printed on stdout for -h / --help). */
  ArgParser (int argc, char** argv, std::string help) : help_ (std::move (help))
  {
    for (int i = 1; i < argc; ++i) args_.emplace_back (argv[i]);
    std::string prog = argc > 0 ? argv[0] : "pcl_mg";
    const std::size_t slash = prog.find_last_of ('/');
    toolName () = slash == std::string::npos ? prog : prog.substr (slash + 1);
    toolSynopsis () = synopsis ();
  }

  /** \brief An integer flag in [lo, hi]. */
  void
  addInt (const std::string& flag, int& target, long long lo, long long hi)
  {
    add (flag, true, [&target, flag, lo, hi] (const std::string& v) {
      long long x = 0;
      std::string why;
      if (!parseStrictInt (v, lo, hi, x, why))
        throw UsageError (flag + " wants a whole number in [" + std::to_string (lo) + ", " + std::to_string (hi) + "], " + pcl_multigpu_examples::quoted (v) + " " + why);
      target = static_cast<int> (x);
    });
  }

  /** \brief A real flag: lo < v (or lo <= v with \a lo_closed), v <= hi. The engine computes in float, so
   *  \a hi is at most the largest float (above it a value would turn into inf there), unless \a allow_inf
   *  lets an explicit "inf" through. */
  void
  addReal (const std::string& flag, double& target, double lo, bool lo_closed, double hi = std::numeric_limits<float>::max (),
           bool allow_inf = false)
  {
    add (flag, true, [&target, flag, lo, lo_closed, hi, allow_inf] (const std::string& v) {
      double x = 0;
      std::string why;
      const bool ok = parseStrictDouble (v, allow_inf, x, why);
      if (!ok || (lo_closed ? x < lo : x <= lo) || (x > hi && !(allow_inf && std::isinf (x)))) {
        std::ostringstream range;
        range << (lo_closed ? ">= " : "> ") << lo;
        if (hi < std::numeric_limits<float>::max ()) range << " and <= " << hi;
        else if (!ok || x > hi) range << " and at most " << hi << (allow_inf ? " (or inf)" : "");
        throw UsageError (flag + " wants a number " + range.str () + ", " + pcl_multigpu_examples::quoted (v) + " " + (ok ? "is out of range" : why));
      }
      target = x;
    });
  }

  /** \brief A float flag (stored as float, checked as addReal; above the largest float it would be inf). */
  void
  addReal (const std::string& flag, float& target, double lo, bool lo_closed, double hi = std::numeric_limits<float>::max ())
  {
    auto holder = std::make_shared<double> ();
    addReal (flag, *holder, lo, lo_closed, std::min<double> (hi, std::numeric_limits<float>::max ()));
    float* t = &target;
    post_.push_back ([holder, t, flag, this] {
      if (given (flag)) *t = static_cast<float> (*holder);
    });
  }

  /** \brief Any finite real (a float, as the engine takes it: at most the largest float in magnitude). */
  void
  addFinite (const std::string& flag, float& target)
  {
    const double big = std::numeric_limits<float>::max ();
    add (flag, true, [&target, flag, big] (const std::string& v) {
      double x = 0;
      std::string why;
      const bool ok = parseStrictDouble (v, false, x, why);
      if (!ok || std::fabs (x) > big) throw UsageError (flag + " wants a finite number, " + pcl_multigpu_examples::quoted (v) + " " + (ok ? "is out of range" : why));
      target = static_cast<float> (x);
    });
  }

  /** \brief A string flag; \a check (may be empty) returns an error text for a value it refuses. */
  void
  addString (const std::string& flag, std::string& target, std::function<std::string (const std::string&)> check = {})
  {
    add (flag, true, [&target, flag, check] (const std::string& v) {
      if (v.empty ()) throw UsageError (flag + " wants a value");
      if (check) {
        const std::string why = check (v);
        if (!why.empty ()) throw UsageError (flag + " " + why);
      }
      target = v;
    });
  }

  /** \brief A switch (no value). */
  void
  addSwitch (const std::string& flag, bool& target)
  {
    add (flag, false, [&target] (const std::string&) { target = true; });
  }

  /** \brief Reads the command line. Returns false when -h / --help was asked (the help is printed, exit 0).
   *  Throws UsageError for anything wrong. "--" ends the flags: what follows is positional (a file named
   *  "-x.pcd"). */
  bool
  parse ()
  {
    std::vector<char*> argv;
    argv.push_back (const_cast<char*> (toolName ().c_str ()));
    for (auto& a : args_) {
      if (a == "--") break;
      argv.push_back (const_cast<char*> (a.c_str ()));
    }
    if (pcl::console::find_switch (static_cast<int> (argv.size ()), argv.data (), "-h") ||
        pcl::console::find_switch (static_cast<int> (argv.size ()), argv.data (), "--help")) {
      std::fputs (help_.c_str (), stdout);
      std::fflush (stdout);
      return false;
    }
    bool flags_over = false;
    for (std::size_t i = 0; i < args_.size (); ++i) {
      const std::string& a = args_[i];
      if (!flags_over && a == "--") {
        flags_over = true;
        continue;
      }
      if (!flags_over && a.size () > 1 && a[0] == '-') {
        const auto it = flags_.find (a);
        if (it == flags_.end ()) throw UsageError ("unknown option " + pcl_multigpu_examples::quoted (a));
        if (given_.count (a)) throw UsageError ("option " + a + " is given twice");
        given_[a] = true;
        std::string value;
        if (it->second.wants_value) {
          if (i + 1 >= args_.size ()) throw UsageError ("option " + a + " wants a value");
          value = args_[++i];
        }
        it->second.set (value);
      } else {
        positional_.push_back (a);
      }
    }
    for (const auto& p : post_) p ();
    return true;
  }

  /** \brief Whether the flag was on the command line. */
  bool given (const std::string& flag) const { return given_.count (flag) != 0; }

  /** \brief The arguments that are not flags or their values, in order. */
  const std::vector<std::string>& positional () const { return positional_; }

  /** \brief Whether the command line was empty (the tools then print their help and exit 1). */
  bool empty () const { return args_.empty (); }

  /** \brief The help text. */
  const std::string& help () const { return help_; }

  /** \brief The help's first "Usage: " line, without the word: the synopsis a command-line error repeats. */
  std::string
  synopsis () const
  {
    const std::size_t at = help_.find ("Usage: ");
    if (at == std::string::npos) return toolName () + " [options]";
    const std::size_t from = at + 7, eol = help_.find ('\n', from);
    return help_.substr (from, eol == std::string::npos ? std::string::npos : eol - from);
  }

private:
  struct Flag
  {
    bool wants_value;
    std::function<void (const std::string&)> set;
  };

  void
  add (const std::string& flag, bool wants_value, std::function<void (const std::string&)> set)
  {
    flags_[flag] = Flag{wants_value, std::move (set)};
  }

  std::string help_;
  std::vector<std::string> args_;
  std::vector<std::string> positional_;
  std::map<std::string, Flag> flags_;
  std::map<std::string, bool> given_;
  std::vector<std::function<void ()>> post_;
};

/** \brief What a command-line error's line ends with: the usage and where the help is. The issue asks for
 *  "a one-line error plus the usage", and the tools promise one line on stderr per error: so both in one. */
inline std::string
usageHint ()
{
  const std::string& s = toolSynopsis ();
  return " (usage: " + (s.empty () ? toolName () + " [options]" : s) + "; " + toolName () + " -h for the options)";
}

} // namespace pcl_multigpu_examples
