/** \file small_linalg.h
 *  \brief Small dense linear algebra shared by the engine's modules (host code): the Cholesky solve of a
 *  symmetric positive definite N x N system, used by ICP's point-to-plane step and the segmentation's jet
 *  fits. */
#pragma once

#include <algorithm>
#include <cmath>

namespace pcl {
namespace multigpu {
namespace detail {

/** \brief Solve A x = b for symmetric positive definite A (its lower triangle is read) by Cholesky,
 *  A = L L^T. False, x untouched, when a pivot is below 1e-12 x the largest |A_ii| (singular or
 *  degenerate: e.g. a plane that slides along itself). */
template <int N>
bool
choleskySolve (const double A[N][N], const double b[N], double x[N])
{
  double L[N][N] = {};
  double scale = 0;
  for (int i = 0; i < N; ++i) scale = std::max (scale, std::abs (A[i][i]));
  for (int i = 0; i < N; ++i)
    for (int j = 0; j <= i; ++j) {
      double s = A[i][j];
      for (int m = 0; m < j; ++m) s -= L[i][m] * L[j][m];
      if (i == j) {
        if (!(s > 1e-12 * scale)) return false;
        L[i][i] = std::sqrt (s);
      } else {
        L[i][j] = s / L[j][j];
      }
    }
  double y[N], r[N];
  for (int i = 0; i < N; ++i) {
    double s = b[i];
    for (int m = 0; m < i; ++m) s -= L[i][m] * y[m];
    y[i] = s / L[i][i];
  }
  for (int i = N - 1; i >= 0; --i) {
    double s = y[i];
    for (int m = i + 1; m < N; ++m) s -= L[m][i] * r[m];
    r[i] = s / L[i][i];
  }
  for (int i = 0; i < N; ++i) x[i] = r[i];
  return true;
}

} // namespace detail
} // namespace multigpu
} // namespace pcl
