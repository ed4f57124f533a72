/** \file tool_progress.h
 *  \brief The tools' progress: a Stage is one step of a run (its name, its clock, the line that ends it),
 *  and on a terminal a bar for it on stderr once it has run kBarAfter (about two seconds), redrawn in
 *  place ('\r') at most kFramesPerSecond times a second by a thread of its own, whatever the library's
 *  callbacks do. Redirected (stderr not a terminal), there is no bar and no thread: a stage prints its end
 *  line alone, on stdout with the tools' other lines, so that a log holds the stage lines and nothing
 *  else, and stderr keeps to the one line of an error.
 *
 *  The bar writes to its own copy of the terminal's descriptor, taken when the first Stage is made (before
 *  any CapturedStderr): a capture of stderr around a library call (tool_common.h) neither swallows the bar
 *  nor adds its frames to an error's line.
 *
 *  update() and the callbacks are thread-safe (the library may call them from its worker threads: a
 *  mutex, and atomics for the counts) and never throw. */
#pragma once

#include <sys/ioctl.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdarg>
#include <cstdio>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <utility>

namespace pcl_multigpu_examples {

/** \brief "1,234,567". */
inline std::string
withCommas (std::size_t v)
{
  std::string s = std::to_string (v);
  for (std::ptrdiff_t i = static_cast<std::ptrdiff_t> (s.size ()) - 3; i > 0; i -= 3) s.insert (static_cast<std::size_t> (i), ",");
  return s;
}

/** \brief printf into a string (a stage's line). */
inline std::string
formatted (const char* fmt, ...) __attribute__ ((format (printf, 1, 2)));
inline std::string
formatted (const char* fmt, ...)
{
  va_list ap;
  va_start (ap, fmt);
  char small[512];
  const int n = std::vsnprintf (small, sizeof small, fmt, ap);
  va_end (ap);
  if (n < 0) return std::string ();
  if (static_cast<std::size_t> (n) < sizeof small) return std::string (small, static_cast<std::size_t> (n));
  std::string big (static_cast<std::size_t> (n) + 1, '\0');
  va_start (ap, fmt);
  std::vsnprintf (&big[0], big.size (), fmt, ap);
  va_end (ap);
  big.resize (static_cast<std::size_t> (n));
  return big;
}

namespace detail {

/** \brief The terminal the bars go to: a copy of stderr's descriptor when stderr is a terminal (checked
 *  once, at the first call), else -1 (no bar). */
inline int
barDescriptor ()
{
  static const int fd = isatty (STDERR_FILENO) ? dup (STDERR_FILENO) : -1;
  return fd;
}

/** \brief Columns of the terminal (80 when it does not say). */
inline int
terminalColumns (int fd)
{
  struct winsize ws;
  if (ioctl (fd, TIOCGWINSZ, &ws) == 0 && ws.ws_col > 0) return ws.ws_col;
  return 80;
}

inline void
writeAll (int fd, const std::string& s)
{
  std::size_t off = 0;
  while (off < s.size ()) {
    const ssize_t w = ::write (fd, s.data () + off, s.size () - off);
    if (w <= 0) return; // a bar that cannot be drawn is no error
    off += static_cast<std::size_t> (w);
  }
}

} // namespace detail

/** \brief One stage of a tool's run. Made when the stage begins; end() prints its line (on stdout); the
 *  destructor (a stage left by an exception, or one that prints no line) only takes the bar away. */
class Stage
{
public:
  /** \brief A bar appears once a stage has run this long. */
  static constexpr double kBarAfter = 2.0;
  static constexpr int kFramesPerSecond = 10;

  explicit Stage (std::string name) : name_ (std::move (name)), start_ (Clock::now ()), fd_ (detail::barDescriptor ())
  {
    if (fd_ >= 0) {
      try {
        ticker_ = std::thread ([this] { tick (); });
      } catch (...) { // no thread: no bar, the stage goes on
      }
    }
  }

  ~Stage () { stop (); }
  Stage (const Stage&) = delete;
  Stage& operator= (const Stage&) = delete;

  /** \brief done of total (total 0: not known; the bar then shows the elapsed time). Thread-safe. */
  void
  update (std::size_t done, std::size_t total) noexcept
  {
    total_.store (total, std::memory_order_relaxed);
    done_.store (done, std::memory_order_relaxed);
  }

  /** \brief What the stage is doing now (the bar reads "name: what"); its counts start again. */
  void
  step (const std::string& what) noexcept
  {
    try {
      std::lock_guard<std::mutex> lock (mutex_);
      step_ = what;
    } catch (...) {
    }
    update (0, 0);
  }

  /** \brief For a library's (done, total) callback. */
  std::function<void (std::size_t, std::size_t)>
  callback ()
  {
    return [this] (std::size_t done, std::size_t total) { update (done, total); };
  }
  /** \brief For a callback of ints (SmoothProgress). */
  std::function<void (int, int)>
  intCallback ()
  {
    return [this] (int done, int total) { update (static_cast<std::size_t> (std::max (0, done)), static_cast<std::size_t> (std::max (0, total))); };
  }
  /** \brief For a library's (step, done, total) callback: the step shown after the name. */
  std::function<void (const char*, std::size_t, std::size_t)>
  stepCallback ()
  {
    return [this] (const char* what, std::size_t done, std::size_t total) {
      try {
        std::lock_guard<std::mutex> lock (mutex_);
        if (what && step_ != what) step_ = what;
      } catch (...) {
      }
      update (done, total);
    };
  }

  /** \brief Seconds since the stage began. */
  double
  seconds () const
  {
    return std::chrono::duration<double> (Clock::now () - start_).count ();
  }
  double milliseconds () const { return 1e3 * seconds (); }
  const std::string& name () const { return name_; }

  /** \brief The stage is over: the bar taken away, then `line` (a newline added) on stdout. */
  void
  end (const std::string& line)
  {
    stop ();
    std::fputs ((line + "\n").c_str (), stdout);
    std::fflush (stdout);
  }

private:
  using Clock = std::chrono::steady_clock;

  /** \brief The ticker stopped and the bar cleared, once. */
  void
  stop () noexcept
  {
    {
      std::lock_guard<std::mutex> lock (mutex_);
      if (stopped_) return;
      stopped_ = true;
      if (drawn_ > 0) {
        try {
          detail::writeAll (fd_, "\r" + std::string (drawn_, ' ') + "\r");
        } catch (...) {
        }
        drawn_ = 0;
      }
    }
    wake_.notify_all ();
    if (ticker_.joinable ()) ticker_.join ();
  }

  /** \brief The ticker's thread: a frame every 1 / kFramesPerSecond s once kBarAfter has passed. */
  void
  tick () noexcept
  {
    try {
      std::unique_lock<std::mutex> lock (mutex_);
      for (int frame = 0; !stopped_; ++frame) {
        wake_.wait_for (lock, std::chrono::milliseconds (1000 / kFramesPerSecond));
        if (stopped_) break;
        const double s = seconds ();
        if (s < kBarAfter) continue;
        std::string f = this->frame (s, frame);
        if (f == last_) continue; // nothing moved
        last_ = f;
        const std::size_t width = f.size ();
        if (width < drawn_) f += std::string (drawn_ - width, ' ');
        detail::writeAll (fd_, "\r" + f);
        drawn_ = std::max (drawn_, width);
      }
    } catch (...) { // no more frames
    }
  }

  /** \brief "name: step [=====>     ]  45%  1,234/2,740  12 s", cut to the terminal's width; a step
   *  without a count (total 0, or 1: begun and ended only) shows a block going to and fro. */
  std::string
  frame (double s, int tick) const
  {
    const std::size_t done = done_.load (std::memory_order_relaxed), total = total_.load (std::memory_order_relaxed);
    const bool counted = total > 1;
    const int columns = detail::terminalColumns (fd_);
    std::string label = name_ + (step_.empty () ? "" : ": " + step_);
    char tail[96];
    int tail_most = 0; // the widest tail of this total: the bar keeps its width as the counts grow
    if (counted) {
      const double f = std::min (1.0, static_cast<double> (done) / static_cast<double> (total));
      const std::string all = withCommas (total);
      std::snprintf (tail, sizeof tail, " %3d%%  %s/%s  %.0f s", static_cast<int> (100.0 * f), withCommas (std::min (done, total)).c_str (), all.c_str (), s);
      tail_most = static_cast<int> (2 * all.size ()) + 16;
    } else {
      std::snprintf (tail, sizeof tail, "  %.0f s", s);
      tail_most = 10;
    }
    const int bar = std::max (10, std::min (40, columns - 1 - static_cast<int> (label.size ()) - tail_most - 3));
    std::string b (static_cast<std::size_t> (bar), ' ');
    if (counted) {
      const int filled = static_cast<int> (static_cast<double> (bar) * std::min (1.0, static_cast<double> (done) / static_cast<double> (total)));
      for (int i = 0; i < filled; ++i) b[static_cast<std::size_t> (i)] = '=';
      if (filled < bar) b[static_cast<std::size_t> (filled)] = '>';
    } else { // not known: a block going to and fro
      const int span = std::max (1, bar - 3), p = tick % (2 * span), at = p < span ? p : 2 * span - p;
      for (int i = 0; i < 3 && at + i < bar; ++i) b[static_cast<std::size_t> (at + i)] = "<=>"[i];
    }
    std::string out = label + " [" + b + "]" + tail;
    if (static_cast<int> (out.size ()) > columns - 1) out.resize (static_cast<std::size_t> (std::max (0, columns - 1)));
    return out;
  }

  const std::string name_;
  const Clock::time_point start_;
  const int fd_;
  std::atomic<std::size_t> done_{0}, total_{0};
  mutable std::mutex mutex_; // step_, drawn_, stopped_, and the writes to the terminal
  std::condition_variable wake_;
  std::string step_;
  std::size_t drawn_ = 0; // width of the frame on the terminal (0: none)
  std::string last_;      // that frame
  bool stopped_ = false;
  std::thread ticker_;
};

/** \brief A stage a step, for a library call that names its steps ((step, done, total) callbacks:
 *  SegmentationProgress, GeodesicProgress, OrientationProgress): each step a Stage of its own, its line
 *  ("<indent><step>: 812.3 ms") printed when the next step begins or at finish(). Thread-safe. */
class StepStages
{
public:
  explicit StepStages (std::string indent = "  ") : indent_ (std::move (indent)) { detail::barDescriptor (); }
  ~StepStages ()
  {
    std::lock_guard<std::mutex> lock (mutex_);
    current_.reset (); // left by an exception: the bar away, no line
  }

  std::function<void (const char*, std::size_t, std::size_t)>
  callback ()
  {
    return [this] (const char* step, std::size_t done, std::size_t total) {
      try {
        std::lock_guard<std::mutex> lock (mutex_);
        const std::string name = step ? step : "";
        if (!current_ || current_->name () != indent_ + name) {
          endCurrent ();
          current_.reset (new Stage (indent_ + name));
        }
        current_->update (done, total);
      } catch (...) {
      }
    };
  }

  /** \brief The last step's line. */
  void
  finish ()
  {
    std::lock_guard<std::mutex> lock (mutex_);
    endCurrent ();
  }

private:
  void
  endCurrent ()
  {
    if (!current_) return;
    char ms[32];
    std::snprintf (ms, sizeof ms, ": %.1f ms", current_->milliseconds ());
    current_->end (current_->name () + ms);
    current_.reset ();
  }

  const std::string indent_;
  std::mutex mutex_;
  std::unique_ptr<Stage> current_;
};

} // namespace pcl_multigpu_examples
