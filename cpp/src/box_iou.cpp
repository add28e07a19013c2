#include "det6d/box_iou.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <vector>

#include <Eigen/Geometry>  // cross products

#include "box_geometry.h"
#include "det6d/boxes.h"
#include "det6d/parallel.h"

namespace det6d {
namespace detail {

namespace {

// Clipping a quadrilateral by 4 lines: a pass keeps the `in` inside vertices and adds one point per
// sign change. On a convex polygon a linear function changes sign twice, but rounding near a
// collinear edge can add changes; still changes ≤ 2·min(in, out), so a pass returns at most 1.5 n
// vertices and four passes at most 4 · 1.5⁴ < 21 < kMaxPolygon.
constexpr int kMaxPolygon = 32;

// Relative tolerance of the 3D plane test: a vertex whose signed distance to a clipping plane is
// within kPlaneRelEps × (extent of the pair) counts as lying on the plane. Without it, a face that
// coincides with a clipping plane (identical boxes, boxes on a common ground plane) has vertices
// scattered by rounding on both sides of that plane and gets cut at arbitrary points. Rounding of
// a signed distance is ~1e-16 of the extent, so 1e-9 is far above noise; the volume error it
// allows is of order 1e-9 × extent × face area, far below any IoU threshold in use.
constexpr double kPlaneRelEps = 1e-9;

// A convex polyhedron: box a clipped by up to 6 planes of box b has at most 12 faces. A clip keeps
// the inside vertices and adds at most one vertex per face it crosses (≤ 12), and the 2F − 4 bound
// of convex polyhedra keeps the compacted vertex count near 20; a face gains at most one vertex
// per clip (4 + 6 = 10). The capacities below leave a wide margin over those bounds, and are
// checked anyway (a std::runtime_error, never an out-of-bounds write).
constexpr int kMaxVerts = 96;
constexpr int kMaxFaces = 16;
constexpr int kMaxFaceVerts = 32;

struct Polyhedron {
  Vec3 v[kMaxVerts];
  int nv = 0;
  int face_len[kMaxFaces];
  int face[kMaxFaces][kMaxFaceVerts];
  int nf = 0;
};

// Faces of a box in OpenPCDet corner order, counter-clockwise seen from outside.
const int kBoxFaces[6][4] = {{0, 1, 2, 3}, {4, 7, 6, 5}, {0, 4, 5, 1},
                             {2, 6, 7, 3}, {0, 3, 7, 4}, {1, 5, 6, 2}};

inline double cross2(double ax, double ay, double bx, double by) { return ax * by - ay * bx; }

// A monotone stand-in for atan2(y, x) in [0, 4): sorts directions the same way, without trig.
inline double pseudo_angle(double x, double y) {
  const double s = std::fabs(x) + std::fabs(y);
  if (s == 0.0) return 0.0;
  const double p = x / s;  // in [-1, 1]
  return y >= 0.0 ? 1.0 - p : 3.0 + p;
}

[[noreturn]] void capacity_error(const char* what) {
  throw std::runtime_error(format("det6d internal error: polyhedron clipping exceeded ", what,
                                  " capacity (please report the boxes)"));
}

enum class ClipResult { kUnchanged, kEmpty, kClipped };

// Keeps the part of `in` with n·x ≤ d (outward normal n) in `out`.
ClipResult clip_polyhedron(const Polyhedron& in, const Vec3& n, double d, double eps,
                           Polyhedron& out) {
  double s[kMaxVerts];
  signed char cls[kMaxVerts];
  bool any_in = false, any_out = false;
  // Component expressions in the hot loops rather than Eigen's dot / vector assignment: Eigen
  // splits a 3-vector into a 2-lane packet plus a scalar, which measured 13-17 % slower on the
  // whole clipping (benchmarks/README.md, "Design measurements"); the rounding order is the same.
  const double n0 = n[0], n1 = n[1], n2 = n[2];
  for (int i = 0; i < in.nv; ++i) {
    const Vec3& v = in.v[i];
    s[i] = ((n0 * v[0] + n1 * v[1]) + n2 * v[2]) - d;
    cls[i] = s[i] > eps ? 1 : (s[i] < -eps ? -1 : 0);
    any_in |= cls[i] < 0;
    any_out |= cls[i] > 0;
  }
  if (!any_out) return ClipResult::kUnchanged;
  if (!any_in) return ClipResult::kEmpty;

  int remap[kMaxVerts];
  out.nv = 0;
  for (int i = 0; i < in.nv; ++i) {
    if (cls[i] > 0) {
      remap[i] = -1;
      continue;
    }
    remap[i] = out.nv;
    Vec3& o = out.v[out.nv++];
    o[0] = in.v[i][0];
    o[1] = in.v[i][1];
    o[2] = in.v[i][2];
  }
  // Cap candidates: the vertices on the plane and the new edge points.
  int cap[kMaxVerts];
  int ncap = 0;
  for (int i = 0; i < in.nv; ++i)
    if (cls[i] == 0) cap[ncap++] = remap[i];
  // New vertices keyed by their edge (inside vertex, outside vertex), created once so that the two
  // faces sharing the edge use the same point; computed from the inside end, always the same way.
  int key_in[kMaxVerts], key_out[kMaxVerts], key_idx[kMaxVerts];
  int nkeys = 0;
  auto edge_point = [&](int i_in, int j_out) -> int {
    for (int k = 0; k < nkeys; ++k)
      if (key_in[k] == i_in && key_out[k] == j_out) return key_idx[k];
    if (out.nv >= kMaxVerts) capacity_error("vertex");
    const double t = s[i_in] / (s[i_in] - s[j_out]);  // s_in < -eps < eps < s_out: t in (0, 1)
    const Vec3& p = in.v[i_in];
    const Vec3& q = in.v[j_out];
    Vec3& o = out.v[out.nv];
    o[0] = p[0] + t * (q[0] - p[0]);
    o[1] = p[1] + t * (q[1] - p[1]);
    o[2] = p[2] + t * (q[2] - p[2]);
    key_in[nkeys] = i_in;
    key_out[nkeys] = j_out;
    key_idx[nkeys] = out.nv;
    ++nkeys;
    cap[ncap++] = out.nv;
    return out.nv++;
  };
  out.nf = 0;
  for (int f = 0; f < in.nf; ++f) {
    if (out.nf >= kMaxFaces) capacity_error("face count");
    int* dst = out.face[out.nf];  // written in place; kept only if it has >= 3 vertices
    int len = 0;
    const int m = in.face_len[f];
    const int* src = in.face[f];
    for (int k = 0; k < m; ++k) {
      const int i = src[k], j = src[k + 1 == m ? 0 : k + 1];
      if (len + 2 > kMaxFaceVerts) capacity_error("face");
      if (cls[i] <= 0) dst[len++] = remap[i];
      if (cls[i] < 0 && cls[j] > 0) dst[len++] = edge_point(i, j);
      else if (cls[i] > 0 && cls[j] < 0) dst[len++] = edge_point(j, i);
    }
    if (len < 3) continue;
    out.face_len[out.nf++] = len;
  }
  if (ncap >= 3) {
    if (out.nf >= kMaxFaces) capacity_error("face count");
    if (ncap > kMaxFaceVerts) capacity_error("cap");
    // Order the cap counter-clockwise about n (outward): basis (u, w) with u × w = n.
    Vec3 u = std::fabs(n[0]) < 0.9 ? Vec3(0.0, n[2], -n[1])   // n × e_x
                                   : Vec3(-n[2], 0.0, n[0]);  // n × e_y
    u /= u.norm();  // not normalized(): that multiplies by 1 / norm, another rounding
    const Vec3 w = n.cross(u);
    double g0 = 0.0, g1 = 0.0, g2 = 0.0;  // components: see the plane test above
    for (int k = 0; k < ncap; ++k) {
      const Vec3& v = out.v[cap[k]];
      g0 += v[0];
      g1 += v[1];
      g2 += v[2];
    }
    g0 /= static_cast<double>(ncap);
    g1 /= static_cast<double>(ncap);
    g2 /= static_cast<double>(ncap);
    double ang[kMaxVerts];
    for (int k = 0; k < ncap; ++k) {
      const Vec3& v = out.v[cap[k]];
      const double q0 = v[0] - g0, q1 = v[1] - g1, q2 = v[2] - g2;
      ang[k] = pseudo_angle((q0 * u[0] + q1 * u[1]) + q2 * u[2],
                            (q0 * w[0] + q1 * w[1]) + q2 * w[2]);
    }
    for (int k = 1; k < ncap; ++k) {  // insertion sort: ncap ≤ 12 in practice
      const double ak = ang[k];
      const int ck = cap[k];
      int j = k - 1;
      for (; j >= 0 && ang[j] > ak; --j) {
        ang[j + 1] = ang[j];
        cap[j + 1] = cap[j];
      }
      ang[j + 1] = ak;
      cap[j + 1] = ck;
    }
    out.face_len[out.nf] = ncap;
    std::copy(cap, cap + ncap, out.face[out.nf]);
    ++out.nf;
  }
  return ClipResult::kClipped;
}

double polyhedron_volume(const Polyhedron& p) {
  double vol = 0.0;
  for (int f = 0; f < p.nf; ++f) {
    const Vec3& a = p.v[p.face[f][0]];
    for (int k = 1; k + 1 < p.face_len[f]; ++k) {  // a · (b × c), in components (see above)
      const Vec3& b = p.v[p.face[f][k]];
      const Vec3& c = p.v[p.face[f][k + 1]];
      vol += (a[0] * (b[1] * c[2] - b[2] * c[1]) + a[1] * (b[2] * c[0] - b[0] * c[2])) +
             a[2] * (b[0] * c[1] - b[1] * c[0]);
    }
  }
  return vol / 6.0;
}

inline bool bounds_overlap_2d(const BevBox& a, const BevBox& b) {
  return a.xmin < b.xmax && b.xmin < a.xmax && a.ymin < b.ymax && b.ymin < a.ymax;
}

inline bool bounds_overlap_3d(const SolidBox& a, const SolidBox& b) {
  return a.lo[0] < b.hi[0] && b.lo[0] < a.hi[0] && a.lo[1] < b.hi[1] && b.lo[1] < a.hi[1] &&
         a.lo[2] < b.hi[2] && b.lo[2] < a.hi[2];
}

}  // namespace

void make_bev_box(const double* row, BevBox& o) {
  o.cx = row[kBoxX];
  o.cy = row[kBoxY];
  o.hx = 0.5 * row[kBoxDx];
  o.hy = 0.5 * row[kBoxDy];
  o.rz = row[kBoxRz];
  o.c = std::cos(o.rz);
  o.s = std::sin(o.rz);
  // Half extents of the rotated rectangle along x and y.
  const double ex = std::fabs(o.c * o.hx) + std::fabs(o.s * o.hy);
  const double ey = std::fabs(o.s * o.hx) + std::fabs(o.c * o.hy);
  o.xmin = o.cx - ex;
  o.xmax = o.cx + ex;
  o.ymin = o.cy - ey;
  o.ymax = o.cy + ey;
  o.valid = row[kBoxDx] > 0.0 && row[kBoxDy] > 0.0;
  o.area = o.valid ? row[kBoxDx] * row[kBoxDy] : 0.0;
}

namespace {

// Fixed order on BEV boxes (lexicographic on the parameters) that picks the clipping frame.
inline bool bev_before(const BevBox& a, const BevBox& b) {
  if (a.cx != b.cx) return a.cx < b.cx;
  if (a.cy != b.cy) return a.cy < b.cy;
  if (a.hx != b.hx) return a.hx < b.hx;
  if (a.hy != b.hy) return a.hy < b.hy;
  return a.rz < b.rz;
}

using Vec2 = Eigen::Vector2d;

// One Sutherland–Hodgman pass against the half-plane sign · coord[axis] <= h.
inline int clip_axis(const Vec2* p, int n, int axis, double sign, double h, Vec2* q) {
  double side[kMaxPolygon];
  for (int k = 0; k < n; ++k) side[k] = h - sign * p[k][axis];
  int m = 0;
  for (int k = 0; k < n; ++k) {
    const int j = k + 1 == n ? 0 : k + 1;
    const bool in_k = side[k] >= 0.0, in_j = side[j] >= 0.0;
    if (in_k) q[m++] = p[k];
    if (in_k != in_j) {  // sides differ in sign, so the denominator is non-zero
      const double t = side[k] / (side[k] - side[j]);
      const int other = 1 - axis;  // only that coordinate is interpolated
      q[m][other] = p[k][other] + t * (p[j][other] - p[k][other]);
      q[m++][axis] = sign * h;  // on the clipping line exactly
    }
  }
  return m;
}

// Area of rectangle a ∩ rectangle b, clipping a's corners in b's local frame, where b is the
// axis-aligned [-hx, hx] × [-hy, hy].
double overlap_in_frame(const BevBox& a, const BevBox& b) {
  Eigen::Matrix2d to_b;  // LiDAR → b's frame
  to_b << b.c, b.s, -b.s, b.c;
  const Vec2 o = to_b * Vec2(a.cx - b.cx, a.cy - b.cy);  // a's centre in b's frame
  const double c = a.c * b.c + a.s * b.s, s = a.s * b.c - a.c * b.s;  // cos, sin of rz_a - rz_b
  Eigen::Matrix2d rot;  // a's frame → b's
  rot << c, -s, s, c;
  const Vec2 corners[4] = {{a.hx, -a.hy}, {a.hx, a.hy}, {-a.hx, a.hy}, {-a.hx, -a.hy}};  // CCW
  Vec2 p[kMaxPolygon], q[kMaxPolygon];
  for (int k = 0; k < 4; ++k) p[k] = o + rot * corners[k];
  int n = clip_axis(p, 4, 0, 1.0, b.hx, q);
  if (n > 0) n = clip_axis(q, n, 0, -1.0, b.hx, p);
  if (n > 0) n = clip_axis(p, n, 1, 1.0, b.hy, q);
  if (n > 0) n = clip_axis(q, n, 1, -1.0, b.hy, p);
  if (n < 3) return 0.0;
  double area2 = 0.0;  // shoelace about the first vertex for precision
  for (int k = 1; k + 1 < n; ++k) {
    const Vec2 e = p[k] - p[0], f = p[k + 1] - p[0];
    area2 += cross2(e[0], e[1], f[0], f[1]);
  }
  return std::max(0.0, 0.5 * area2);
}

}  // namespace

double bev_overlap(const BevBox& a, const BevBox& b) {
  return bev_before(a, b) ? overlap_in_frame(a, b) : overlap_in_frame(b, a);
}

double bev_iou(const BevBox& a, const BevBox& b) {
  if (!a.valid || !b.valid || !bounds_overlap_2d(a, b)) return 0.0;
  const double inter = bev_overlap(a, b);
  const double uni = a.area + b.area - inter;
  if (!(uni > 0.0)) return 0.0;
  return std::min(1.0, std::max(0.0, inter / uni));
}

void make_solid_box(const double* row, int width, SolidBox& o) {
  const double ry = width == 9 ? row[kBoxRy] : 0.0, rx = width == 9 ? row[kBoxRx] : 0.0;
  for (int k = 0; k < 7; ++k) o.row[k] = row[k];
  o.row[kBoxRy] = ry;
  o.row[kBoxRx] = rx;
  o.r = rotation_matrix(row[kBoxRz], ry, rx);
  o.c = Eigen::Map<const Vec3>(row);
  o.h = 0.5 * Eigen::Map<const Vec3>(row + kBoxDx);
  o.lo = o.c;
  o.hi = o.c;
  for (int k = 0; k < 8; ++k) {
    o.corner[k] = o.r * corner_sign(k).cwiseProduct(o.h);
    o.lo = o.lo.cwiseMin(o.c + o.corner[k]);
    o.hi = o.hi.cwiseMax(o.c + o.corner[k]);
  }
  o.radius = o.h.norm();
  o.valid = row[kBoxDx] > 0.0 && row[kBoxDy] > 0.0 && row[kBoxDz] > 0.0;
  o.volume = o.valid ? row[kBoxDx] * row[kBoxDy] * row[kBoxDz] : 0.0;
  o.upright = ry == 0.0 && rx == 0.0;
  make_bev_box(row, o.bev);
}

namespace {

// True if one of the 6 face normals of a or b separates the boxes (strictly, beyond eps): the
// cheap half of the separating-axis test, which rejects most near misses before any clipping.
bool face_axes_separate(const SolidBox& a, const SolidBox& b, const Vec3& dc, double eps) {
  const Mat3 rel = a.r.transpose() * b.r;  // rel(i, j) = a's axis i · b's axis j
  const Mat3 abs_rel = rel.cwiseAbs();
  for (int i = 0; i < 3; ++i)  // a's axes
    if (std::fabs(a.r.col(i).dot(dc)) > a.h[i] + abs_rel.row(i).dot(b.h) + eps) return true;
  for (int j = 0; j < 3; ++j)  // b's axes
    if (std::fabs(b.r.col(j).dot(dc)) > b.h[j] + abs_rel.col(j).dot(a.h) + eps) return true;
  return false;
}

double clip_box_by_box(const SolidBox& a, const SolidBox& b) {
  const Vec3 dc = b.c - a.c;  // coordinates relative to a's centre
  const double dist = dc.norm();
  if (dist >= a.radius + b.radius) return 0.0;
  // A separating face plane means an empty (or, within eps, flat) intersection: volume 0.
  const double eps = kPlaneRelEps * (dist + a.radius + b.radius);
  if (face_axes_separate(a, b, dc, eps)) return 0.0;
  Polyhedron p[2];
  Polyhedron* cur = &p[0];
  Polyhedron* nxt = &p[1];
  cur->nv = 8;
  for (int k = 0; k < 8; ++k) cur->v[k] = a.corner[k];
  cur->nf = 6;
  for (int f = 0; f < 6; ++f) {
    cur->face_len[f] = 4;
    for (int k = 0; k < 4; ++k) cur->face[f][k] = kBoxFaces[f][k];
  }
  for (int axis = 0; axis < 3; ++axis) {
    for (int sign = -1; sign <= 1; sign += 2) {
      const Vec3 nrm = static_cast<double>(sign) * b.r.col(axis);
      const double d = nrm.dot(dc) + b.h[axis];
      const ClipResult res = clip_polyhedron(*cur, nrm, d, eps, *nxt);
      if (res == ClipResult::kEmpty) return 0.0;
      if (res == ClipResult::kClipped) std::swap(cur, nxt);
    }
  }
  return std::max(0.0, polyhedron_volume(*cur));
}

}  // namespace

double solid_overlap(const SolidBox& a, const SolidBox& b) {
  const bool a_first = std::lexicographical_compare(a.row, a.row + 9, b.row, b.row + 9);
  return a_first ? clip_box_by_box(a, b) : clip_box_by_box(b, a);
}

double solid_iou(const SolidBox& a, const SolidBox& b) {
  if (!a.valid || !b.valid || !bounds_overlap_3d(a, b)) return 0.0;
  double inter;
  if (a.upright && b.upright) {
    const double zlo = std::max(a.c[2] - a.h[2], b.c[2] - b.h[2]);
    const double zhi = std::min(a.c[2] + a.h[2], b.c[2] + b.h[2]);
    if (!(zhi > zlo)) return 0.0;
    inter = bev_overlap(a.bev, b.bev) * (zhi - zlo);
  } else {
    inter = solid_overlap(a, b);
  }
  const double uni = a.volume + b.volume - inter;
  if (!(uni > 0.0)) return 0.0;
  return std::min(1.0, std::max(0.0, inter / uni));
}

}  // namespace detail

namespace {

// Rows per thread chunk: below this the thread start-up costs more than the work.
constexpr Index kRowGrain = 16;

template <typename Geom, typename Make, typename Iou>
void iou_matrix(const double* a, Index n, int wa, const double* b, Index m, int wb, double* out,
                Make make, Iou iou) {
  check_box_width(wa, "boxes_a");
  check_box_width(wb, "boxes_b");
  check_finite_boxes(a, n, wa, "boxes_a");
  check_finite_boxes(b, m, wb, "boxes_b");
  std::vector<Geom> ga(static_cast<size_t>(n)), gb(static_cast<size_t>(m));
  for (Index i = 0; i < n; ++i) make(a + i * wa, wa, ga[i]);
  for (Index j = 0; j < m; ++j) make(b + j * wb, wb, gb[j]);
  parallel_for(n, std::max<Index>(kRowGrain, 4096 / std::max<Index>(m, 1)),
               [&](Index lo, Index hi) {
                 for (Index i = lo; i < hi; ++i)
                   for (Index j = 0; j < m; ++j) out[i * m + j] = iou(ga[i], gb[j]);
               });
}

template <typename Geom, typename Make, typename Iou>
void iou_pairs(const double* a, int wa, const double* b, int wb, Index n, double* out, Make make,
               Iou iou) {
  check_box_width(wa, "boxes_a");
  check_box_width(wb, "boxes_b");
  check_finite_boxes(a, n, wa, "boxes_a");
  check_finite_boxes(b, n, wb, "boxes_b");
  parallel_for(n, 256, [&](Index lo, Index hi) {
    for (Index i = lo; i < hi; ++i) {
      Geom x, y;
      make(a + i * wa, wa, x);
      make(b + i * wb, wb, y);
      out[i] = iou(x, y);
    }
  });
}

void make_bev(const double* row, int, detail::BevBox& o) { detail::make_bev_box(row, o); }

}  // namespace

void iou_bev(const double* a, Index n, int wa, const double* b, Index m, int wb, double* out) {
  iou_matrix<detail::BevBox>(a, n, wa, b, m, wb, out, make_bev, detail::bev_iou);
}

void iou_bev_aligned(const double* a, int wa, const double* b, int wb, Index n, double* out) {
  iou_pairs<detail::BevBox>(a, wa, b, wb, n, out, make_bev, detail::bev_iou);
}

void iou_3d(const double* a, Index n, int wa, const double* b, Index m, int wb, double* out) {
  iou_matrix<detail::SolidBox>(a, n, wa, b, m, wb, out, detail::make_solid_box,
                               detail::solid_iou);
}

void iou_3d_aligned(const double* a, int wa, const double* b, int wb, Index n, double* out) {
  iou_pairs<detail::SolidBox>(a, wa, b, wb, n, out, detail::make_solid_box, detail::solid_iou);
}

}  // namespace det6d
