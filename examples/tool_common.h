/** \file tool_common.h
 *  \brief What the example tools share: the flag parser (tool_args.h), the checked input and the atomic
 *  output (tool_io.h), the device pool from --devices, and the one-line error at the end of main(). */
#pragma once

#include <cstdio>
#include <cstdlib>
#include <exception>
#include <functional>
#include <new>
#include <string>
#include <unistd.h>

#include "pcl_multigpu/runtime/device_pool.h"
#include "tool_args.h"
#include "tool_io.h"

namespace pcl_multigpu_examples {

/** \brief What the library said on stderr while a CapturedStderr held it, when an exception ended the capture
 *  (runTool adds it to that exception's line). */
inline std::string&
libraryNote ()
{
  static std::string note;
  return note;
}

/** \brief Holds what the library writes on stderr (PCL_ERROR, PCL_WARN) while alive, so that a failure can
 *  be told in the tool's one line with the library's reason in it. text() ends the capture; release() ends
 *  it and writes the text out after all (a run that went through keeps its warnings). */
class CapturedStderr
{
public:
  CapturedStderr () : unwinding_ (std::uncaught_exceptions ())
  {
    std::fflush (stderr);
    file_ = std::tmpfile ();
    saved_ = file_ ? dup (STDERR_FILENO) : -1;
    if (saved_ >= 0) dup2 (fileno (file_), STDERR_FILENO);
  }
  /** \brief Left by an exception: what was held goes to libraryNote() (runTool adds it to the exception's
   *  line), not to stderr, which gets one line per error. */
  ~CapturedStderr ()
  {
    if (std::uncaught_exceptions () > unwinding_) {
      const std::string t = text ();
      if (!t.empty ()) libraryNote () = t;
    }
    release ();
  }

  /** \brief Stops the capture; the text captured (no longer written out), newlines folded into spaces. */
  std::string
  text ()
  {
    stop ();
    std::string one;
    one.swap (text_); // told by the caller now, not written out again at the end
    while (!one.empty () && (one.back () == '\n' || one.back () == ' ')) one.pop_back ();
    for (char& c : one)
      if (c == '\n') c = ' ';
    return one;
  }

  /** \brief Stops the capture and writes what it held to stderr. */
  void
  release ()
  {
    stop ();
    if (!text_.empty ()) std::fputs (text_.c_str (), stderr);
    text_.clear ();
  }

private:
  void
  stop ()
  {
    if (saved_ < 0) return;
    std::fflush (stderr);
    dup2 (saved_, STDERR_FILENO);
    close (saved_);
    saved_ = -1;
    std::rewind (file_);
    char buf[4096];
    std::size_t got;
    while ((got = std::fread (buf, 1, sizeof (buf), file_)) > 0) text_.append (buf, got);
    std::fclose (file_);
    file_ = nullptr;
  }

  std::FILE* file_ = nullptr;
  int saved_ = -1;
  int unwinding_ = 0;
  std::string text_;
};

/** \brief The pool of \a spec (--devices), else the default one (PCL_MULTIGPU_DEVICES, else every GPU,
 *  else the CPU). A spec that cannot be satisfied (a malformed one, cuda on a CPU-only build, a GPU that
 *  is not there) is a UsageError: the engine's exception, in one line. */
inline pcl::multigpu::DevicePool::Ptr
makePool (const std::string& spec)
{
  try {
    if (!spec.empty ()) return pcl::multigpu::DevicePool::create (spec);
    // Without PCL_MULTIGPU_DEVICES and a GPU, the default pool says on stderr that it runs on the CPU: on
    // stdout here (the tools print their devices anyway), so that stderr holds nothing but the one line of
    // an error that may come later.
    const char* env = std::getenv ("PCL_MULTIGPU_DEVICES");
    if (env && *env) return pcl::multigpu::defaultDevicePool ();
    std::string note;
    pcl::multigpu::DevicePool::Ptr pool;
    {
      CapturedStderr said;
      pool = pcl::multigpu::defaultDevicePool ();
      note = said.text ();
    }
    if (!note.empty ()) pcl::console::print_info ("%s\n", note.c_str ());
    return pool;
  } catch (const std::exception& e) {
    const char* env = std::getenv ("PCL_MULTIGPU_DEVICES");
    throw UsageError (std::string (spec.empty () ? "PCL_MULTIGPU_DEVICES=" + std::string (env ? env : "") + ": " : "--devices " + spec + ": ") + e.what ());
  }
}

/** \brief The text every help ends with: the formats read and the environment. */
inline std::string
helpFooter ()
{
  return std::string ("\nInput formats: ") + inputFormats () +
         ".\nThe output is written to a temporary file in its folder and renamed, so a failed or interrupted run leaves\n"
         "an earlier output (or the input, when the output is the input) as it was.\n"
         "\"--\" ends the options (for a file whose name starts with '-').\n"
         "Exit status: 0 on success; 1 with one line on stderr for a bad command line, file or write.\n"
         "Environment: PCL_MULTIGPU_DEVICES, the devices when --devices is not given.\n";
}

/** \brief " (the library said: ...)" when libraryNote() holds something, else "". */
inline std::string
noteSuffix ()
{
  return libraryNote ().empty () ? std::string () : " (the library said: " + libraryNote () + ")";
}

/** \brief This process's rank as an MPI launcher numbered it (0 when none did), known before MPI starts. */
inline int
launcherRank ()
{
  for (const char* v : {"OMPI_COMM_WORLD_RANK", "PMIX_RANK", "PMI_RANK"})
    if (const char* s = std::getenv (v)) return std::atoi (s);
  return 0;
}

/** \brief Thrown by a rank of a run under mpirun whose error another rank tells (tool_mpi.h): exit status
 *  1 and no line. */
class QuietExit : public ToolError
{
public:
  QuietExit () : ToolError ("") {}
};

/** \brief Under mpirun with more than one rank (tool_mpi.h): "rank r of R: ", put before an error's line. */
inline std::string&
rankNote ()
{
  static std::string note;
  return note;
}

/** \brief Under mpirun with more than one rank: what ends the job after a rank's error line (MPI_Abort),
 *  so that the other ranks never wait for it in a collective. */
inline std::function<void ()>&
abortHook ()
{
  static std::function<void ()> hook;
  return hook;
}

/** \brief Runs a tool's body and turns what it throws into one line on stderr and exit status 1 (under
 *  mpirun, the line names the rank and the job ends: abortHook()). The body returns the exit status of a
 *  run that went through. */
template <typename Body>
int
runTool (int argc, char** argv, Body&& body)
{
  installSignalHandlers ();
  if (argc > 0) {
    const std::string prog = argv[0];
    const std::size_t slash = prog.find_last_of ('/');
    toolName () = slash == std::string::npos ? prog : prog.substr (slash + 1);
  }
  // Before MPI starts (rankNote() empty) every rank meets the same error: rank 0 tells it.
  auto tell = [] (const std::string& line) {
    if (rankNote ().empty () && launcherRank () != 0) return;
    printErrorLine (rankNote () + line);
  };
  try {
    return body ();
  } catch (const QuietExit&) {
    return 1;
  } catch (const UsageError& e) {
    tell (std::string (e.what ()) + usageHint ());
  } catch (const ToolError& e) {
    tell (e.what ());
  } catch (const std::bad_alloc&) {
    tell ("out of memory");
  } catch (const std::exception& e) {
    tell (e.what () + noteSuffix ());
  } catch (...) {
    tell ("unexpected error" + noteSuffix ());
  }
  if (abortHook ()) abortHook () ();
  return 1;
}

/** \brief The positional arguments of a tool that takes exactly \a names (their meaning, for the message). */
inline void
expectPositional (const ArgParser& args, const std::vector<std::string>& names)
{
  const auto& p = args.positional ();
  if (p.size () < names.size ()) throw UsageError ("missing " + names[p.size ()]);
  if (p.size () > names.size ()) throw UsageError ("unexpected argument '" + p[names.size ()] + "'");
}

/** \brief The tools' start: with no argument at all, the help on stdout and a usage error; then the flags
 *  parsed (false: -h was asked, nothing more to do) and the positionals checked, \a names, or \a demo_names
 *  under --demo. */
inline bool
parseToolArgs (ArgParser& args, const std::vector<std::string>& names, const std::vector<std::string>& demo_names)
{
  if (args.empty ()) {
    std::fputs (args.help ().c_str (), stdout);
    throw UsageError ("no input given");
  }
  if (!args.parse ()) return false;
  expectPositional (args, args.given ("--demo") ? demo_names : names);
  return true;
}

/** \brief The machine's memory, for the checks that a result fits before it is asked for. */
inline double
physicalBytes ()
{
  const long pages = sysconf (_SC_PHYS_PAGES), page = sysconf (_SC_PAGESIZE);
  return pages > 0 && page > 0 ? static_cast<double> (pages) * static_cast<double> (page) : 16e9;
}


/** \brief Refuses a -k whose neighbour lists (n x min(k, n) indices and distances) would not fit in half of
 *  the machine's memory: asked anyway, the run would die of it late, or take the machine down. */
inline void
checkListsFit (const std::string& flag, std::size_t n, long long k)
{
  const double row = static_cast<double> (std::min<long long> (k, static_cast<long long> (n)));
  const double need = static_cast<double> (n) * row * 8.0;
  if (need > 0.5 * physicalBytes ())
    throw UsageError (flag + " " + std::to_string (k) + ": the neighbour lists of " + std::to_string (n) + " points need " +
                      std::to_string (static_cast<long long> (need / 1e9)) + " GB, more than half of this machine's memory");
}

/** \brief A comma-separated triple ("x,y,z"), as --viewpoint takes it. */
inline std::string
checkTriple (const std::string& v)
{
  std::vector<double> t;
  return parseRealList (v, 3, t) ? "" : "wants x,y,z (three finite numbers), got '" + v + "'";
}

} // namespace pcl_multigpu_examples
