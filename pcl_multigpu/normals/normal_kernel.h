/** \file normal_kernel.h
 *  \brief The per-point work of normal estimation, for the host and the device (PCL_MULTIGPU_HD):
 *  covariance of a neighbourhood (in double, shifted by the query point), its smallest eigenvector by a
 *  robust closed-form 3x3 symmetric eigensolver, the curvature lambda0 / (lambda0 + lambda1 + lambda2),
 *  and PCL's viewpoint flip.
 *
 *  The eigensolver follows D. Eberly, "A Robust Eigensolver for 3x3 Symmetric Matrices" (Geometric Tools,
 *  2014, the solver the paper's Section 4.3 cites): scale the matrix by its largest entry, shift by a third
 *  of the trace, eigenvalues in closed form (trigonometric), then the eigenvector of the best-separated
 *  eigenvalue from the largest cross product of two rows of A - lambda I, the middle one inside the plane
 *  orthogonal to it, and the last as their cross product. So nearly planar and degenerate neighbourhoods
 *  (repeated eigenvalues, collinear or coincident points) still give a unit vector. */
#pragma once

#include <cmath>
#include <cstdint>

#include "pcl_multigpu/runtime/hd.h"

namespace pcl {
namespace multigpu {

/** \brief Running sums of a neighbourhood, coordinates shifted by a reference point (the query). */
struct CovarianceSums
{
  double sx = 0, sy = 0, sz = 0, sxx = 0, sxy = 0, sxz = 0, syy = 0, syz = 0, szz = 0;
  int n = 0;

  PCL_MULTIGPU_HD void
  add (double x, double y, double z)
  {
    sx += x;
    sy += y;
    sz += z;
    sxx += x * x;
    sxy += x * y;
    sxz += x * z;
    syy += y * y;
    syz += y * z;
    szz += z * z;
    ++n;
  }
};

namespace detail {

PCL_MULTIGPU_HD void
cross3 (const double a[3], const double b[3], double c[3])
{
  c[0] = a[1] * b[2] - a[2] * b[1];
  c[1] = a[2] * b[0] - a[0] * b[2];
  c[2] = a[0] * b[1] - a[1] * b[0];
}

PCL_MULTIGPU_HD double
dot3 (const double a[3], const double b[3])
{
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

/** \brief Unit eigenvector of symmetric A (a00 a01 a02 a11 a12 a22) for eigenvalue lambda, from the largest
 *  cross product of two rows of A - lambda I; false when all are ~0 (lambda has multiplicity > 1). */
PCL_MULTIGPU_HD bool
eigenvectorFromRows (const double a[6], double lambda, double v[3])
{
  const double r0[3] = {a[0] - lambda, a[1], a[2]};
  const double r1[3] = {a[1], a[3] - lambda, a[4]};
  const double r2[3] = {a[2], a[4], a[5] - lambda};
  double c01[3], c02[3], c12[3];
  cross3 (r0, r1, c01);
  cross3 (r0, r2, c02);
  cross3 (r1, r2, c12);
  const double d01 = dot3 (c01, c01), d02 = dot3 (c02, c02), d12 = dot3 (c12, c12);
  const double* best = c01;
  double dmax = d01;
  if (d02 > dmax) {
    dmax = d02;
    best = c02;
  }
  if (d12 > dmax) {
    dmax = d12;
    best = c12;
  }
  if (!(dmax > 1e-30)) return false;
  const double inv = 1.0 / sqrt (dmax);
  v[0] = best[0] * inv;
  v[1] = best[1] * inv;
  v[2] = best[2] * inv;
  return true;
}

/** \brief Two unit vectors u, w completing unit v to an orthonormal basis. */
PCL_MULTIGPU_HD void
orthogonalComplement (const double v[3], double u[3], double w[3])
{
  if (fabs (v[0]) > fabs (v[1])) {
    const double inv = 1.0 / sqrt (v[0] * v[0] + v[2] * v[2]);
    u[0] = -v[2] * inv;
    u[1] = 0.0;
    u[2] = v[0] * inv;
  } else {
    const double inv = 1.0 / sqrt (v[1] * v[1] + v[2] * v[2]);
    u[0] = 0.0;
    u[1] = v[2] * inv;
    u[2] = -v[1] * inv;
  }
  cross3 (v, u, w);
}

/** \brief Eigenvector for lambda inside the plane orthogonal to v (an eigenvector already known). */
PCL_MULTIGPU_HD void
eigenvectorInPlane (const double a[6], const double v[3], double lambda, double out[3])
{
  double u[3], w[3];
  orthogonalComplement (v, u, w);
  const double au[3] = {a[0] * u[0] + a[1] * u[1] + a[2] * u[2], a[1] * u[0] + a[3] * u[1] + a[4] * u[2],
                        a[2] * u[0] + a[4] * u[1] + a[5] * u[2]};
  const double aw[3] = {a[0] * w[0] + a[1] * w[1] + a[2] * w[2], a[1] * w[0] + a[3] * w[1] + a[4] * w[2],
                        a[2] * w[0] + a[4] * w[1] + a[5] * w[2]};
  // The 2x2 matrix [u w]^T (A - lambda I) [u w]; its null vector (x, y) gives x u + y w.
  const double m00 = dot3 (u, au) - lambda, m01 = dot3 (u, aw), m11 = dot3 (w, aw) - lambda;
  // Its null vector is orthogonal to its larger row (the one that carries the rank).
  const bool first = fabs (m00) >= fabs (m11);
  const double r0 = first ? m00 : m01, r1 = first ? m01 : m11;
  const double len = sqrt (r0 * r0 + r1 * r1);
  const double x = len > 0.0 ? r1 / len : 1.0, y = len > 0.0 ? -r0 / len : 0.0;
  out[0] = x * u[0] + y * w[0];
  out[1] = x * u[1] + y * w[1];
  out[2] = x * u[2] + y * w[2];
}

} // namespace detail

/** \brief Smallest eigenvalue and its unit eigenvector of the symmetric matrix (a00 a01 a02 a11 a12 a22),
 *  and the trace. Always returns a unit vector (any unit vector for a multiple of the identity). */
PCL_MULTIGPU_HD void
smallestEigen (const double in[6], double& lambda0, double normal[3], double& trace)
{
  trace = in[0] + in[3] + in[5];
  double scale = fabs (in[0]);
  for (int i = 1; i < 6; ++i) scale = fmax (scale, fabs (in[i]));
  if (!(scale > 0.0)) {
    lambda0 = 0.0;
    normal[0] = 0.0;
    normal[1] = 0.0;
    normal[2] = 1.0;
    return;
  }
  double a[6];
  for (int i = 0; i < 6; ++i) a[i] = in[i] / scale;
  const double q = (a[0] + a[3] + a[5]) / 3.0;
  const double b00 = a[0] - q, b11 = a[3] - q, b22 = a[5] - q;
  const double p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a[1] * a[1] + a[2] * a[2] + a[4] * a[4]);
  if (!(p2 > 1e-30)) { // a multiple of the identity: every direction is an eigenvector
    lambda0 = q * scale;
    normal[0] = 0.0;
    normal[1] = 0.0;
    normal[2] = 1.0;
    return;
  }
  const double p = sqrt (p2 / 6.0);
  const double c00 = b11 * b22 - a[4] * a[4], c01 = a[1] * b22 - a[4] * a[2], c02 = a[1] * a[4] - b11 * a[2];
  double half_det = (b00 * c00 - a[1] * c01 + a[2] * c02) / (2.0 * p * p * p);
  half_det = fmin (1.0, fmax (-1.0, half_det));
  const double phi = acos (half_det) / 3.0;
  const double two_pi_3 = 2.0943951023931954923;
  const double l2 = q + 2.0 * p * cos (phi);               // largest
  const double l0 = q + 2.0 * p * cos (phi + two_pi_3);    // smallest
  const double l1 = 3.0 * q - l0 - l2;
  lambda0 = l0 * scale;
  double v0[3];
  if (half_det >= 0.0) {
    // lambda2 is the best separated: its vector first, then lambda1's in the orthogonal plane.
    double v2[3], v1[3];
    if (!detail::eigenvectorFromRows (a, l2, v2)) {
      v2[0] = 1.0;
      v2[1] = 0.0;
      v2[2] = 0.0;
    }
    detail::eigenvectorInPlane (a, v2, l1, v1);
    detail::cross3 (v1, v2, v0);
  } else {
    if (!detail::eigenvectorFromRows (a, l0, v0)) {
      double v2[3];
      if (!detail::eigenvectorFromRows (a, l2, v2)) {
        v2[0] = 1.0;
        v2[1] = 0.0;
        v2[2] = 0.0;
      }
      double u[3], w[3];
      detail::orthogonalComplement (v2, u, w);
      v0[0] = u[0];
      v0[1] = u[1];
      v0[2] = u[2];
    }
  }
  const double len = sqrt (detail::dot3 (v0, v0));
  normal[0] = v0[0] / len;
  normal[1] = v0[1] / len;
  normal[2] = v0[2] / len;
}

/** \brief Normal and curvature of a neighbourhood from its sums, flipped toward the viewpoint as PCL's
 *  flipNormalTowardsViewpoint does (from the query point q). NaN when fewer than 3 points. out: nx ny nz curv. */
PCL_MULTIGPU_HD void
normalFromSums (const CovarianceSums& s, const float q[3], const float vp[3], float out[4])
{
  if (s.n < 3) {
    out[0] = out[1] = out[2] = out[3] = NAN;
    return;
  }
  const double inv = 1.0 / s.n;
  const double mx = s.sx * inv, my = s.sy * inv, mz = s.sz * inv;
  const double c[6] = {s.sxx * inv - mx * mx, s.sxy * inv - mx * my, s.sxz * inv - mx * mz,
                       s.syy * inv - my * my, s.syz * inv - my * mz, s.szz * inv - mz * mz};
  double l0, n[3], trace;
  smallestEigen (c, l0, n, trace);
  float nx = static_cast<float> (n[0]), ny = static_cast<float> (n[1]), nz = static_cast<float> (n[2]);
  const float cos_theta = (vp[0] - q[0]) * nx + (vp[1] - q[1]) * ny + (vp[2] - q[2]) * nz;
  if (cos_theta < 0.f) {
    nx = -nx;
    ny = -ny;
    nz = -nz;
  }
  out[0] = nx;
  out[1] = ny;
  out[2] = nz;
  out[3] = trace != 0.0 ? static_cast<float> (fabs (l0 / trace)) : 0.f;
}

} // namespace multigpu
} // namespace pcl
