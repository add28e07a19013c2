#include "det6d/box_iou.h"

#include <algorithm>
#include <cmath>
#include <memory>
#include <stdexcept>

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

// The clipping kernels (this polyhedron, the BEV polygon below) keep plain double arrays and
// loops over the three coordinates rather than Eigen::Vector3d / Vector2d: GCC's SLP vectoriser
// turns those loops into one 2-lane packet plus a scalar per vertex, where the Eigen vectors'
// element-wise code measured 4 % more instructions on the 3-D clip and 6 % on the BEV clip
// (callgrind, 300 x 300 clustered boxes) and 5-9 % more time (benchmarks/README.md, "Refactor
// A/B"). Eigen holds the boxes themselves (SolidBox: Vec3 / Mat3) and their construction.
struct Polyhedron {
  double v[kMaxVerts][3];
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
ClipResult clip_polyhedron(const Polyhedron& in, const double* n, double d, double eps,
                           Polyhedron& out) {
  double s[kMaxVerts];
  signed char cls[kMaxVerts];
  bool any_in = false, any_out = false;
  const double n0 = n[0], n1 = n[1], n2 = n[2];
  for (int i = 0; i < in.nv; ++i) {
    const double* v = in.v[i];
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
    for (int a = 0; a < 3; ++a) out.v[out.nv][a] = in.v[i][a];
    ++out.nv;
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
    for (int a = 0; a < 3; ++a)
      out.v[out.nv][a] = in.v[i_in][a] + t * (in.v[j_out][a] - in.v[i_in][a]);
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
    double u[3];
    if (std::fabs(n0) < 0.9) {  // u = normalize(n × e_x)
      u[0] = 0.0, u[1] = n2, u[2] = -n1;
    } else {  // u = normalize(n × e_y)
      u[0] = -n2, u[1] = 0.0, u[2] = n0;
    }
    const double un = std::sqrt((u[0] * u[0] + u[1] * u[1]) + u[2] * u[2]);
    for (double& c : u) c /= un;  // a division, not a multiplication by 1 / un: the same bits
    const double w[3] = {n1 * u[2] - n2 * u[1], n2 * u[0] - n0 * u[2], n0 * u[1] - n1 * u[0]};
    double g[3] = {0.0, 0.0, 0.0};
    for (int k = 0; k < ncap; ++k)
      for (int a = 0; a < 3; ++a) g[a] += out.v[cap[k]][a];
    for (double& c : g) c /= ncap;
    double ang[kMaxVerts];
    for (int k = 0; k < ncap; ++k) {
      const double* p = out.v[cap[k]];
      const double q[3] = {p[0] - g[0], p[1] - g[1], p[2] - g[2]};
      ang[k] = pseudo_angle(q[0] * u[0] + q[1] * u[1] + q[2] * u[2],
                            q[0] * w[0] + q[1] * w[1] + q[2] * w[2]);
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
    const double* a = p.v[p.face[f][0]];
    for (int k = 1; k + 1 < p.face_len[f]; ++k) {  // a · (b × c), in components (see above)
      const double* b = p.v[p.face[f][k]];
      const double* c = p.v[p.face[f][k + 1]];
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

// One Sutherland–Hodgman pass against the half-plane sign · coord[axis] <= h (x and y in separate
// arrays: see Polyhedron above for why not Eigen::Vector2d).
inline int clip_axis(const double* px, const double* py, int n, int axis, double sign, double h,
                     double* qx, double* qy) {
  double side[kMaxPolygon];
  const double* u = axis == 0 ? px : py;
  for (int k = 0; k < n; ++k) side[k] = h - sign * u[k];
  int m = 0;
  for (int k = 0; k < n; ++k) {
    const int j = k + 1 == n ? 0 : k + 1;
    const bool in_k = side[k] >= 0.0, in_j = side[j] >= 0.0;
    if (in_k) qx[m] = px[k], qy[m] = py[k], ++m;
    if (in_k != in_j) {  // sides differ in sign, so the denominator is non-zero
      const double t = side[k] / (side[k] - side[j]);
      if (axis == 0) {
        qx[m] = sign * h;  // on the clipping line exactly
        qy[m] = py[k] + t * (py[j] - py[k]);
      } else {
        qx[m] = px[k] + t * (px[j] - px[k]);
        qy[m] = sign * h;
      }
      ++m;
    }
  }
  return m;
}

// Area of rectangle a ∩ rectangle b, clipping a's corners in b's local frame, where b is the
// axis-aligned [-hx, hx] × [-hy, hy].
double overlap_in_frame(const BevBox& a, const BevBox& b) {
  const double dx = a.cx - b.cx, dy = a.cy - b.cy;
  const double ox = b.c * dx + b.s * dy, oy = -b.s * dx + b.c * dy;  // a's centre in b's frame
  const double c = a.c * b.c + a.s * b.s, s = a.s * b.c - a.c * b.s;  // cos, sin of rz_a - rz_b
  const double lx[4] = {a.hx, a.hx, -a.hx, -a.hx}, ly[4] = {-a.hy, a.hy, a.hy, -a.hy};  // CCW
  double px[kMaxPolygon], py[kMaxPolygon], qx[kMaxPolygon], qy[kMaxPolygon];
  for (int k = 0; k < 4; ++k) {
    px[k] = ox + (c * lx[k] - s * ly[k]);
    py[k] = oy + (s * lx[k] + c * ly[k]);
  }
  int n = clip_axis(px, py, 4, 0, 1.0, b.hx, qx, qy);
  if (n > 0) n = clip_axis(qx, qy, n, 0, -1.0, b.hx, px, py);
  if (n > 0) n = clip_axis(px, py, n, 1, 1.0, b.hy, qx, qy);
  if (n > 0) n = clip_axis(qx, qy, n, 1, -1.0, b.hy, px, py);
  if (n < 3) return 0.0;
  double area2 = 0.0;  // shoelace about the first vertex for precision
  for (int k = 1; k + 1 < n; ++k)
    area2 += cross2(px[k] - px[0], py[k] - py[0], px[k + 1] - px[0], py[k + 1] - py[0]);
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
bool face_axes_separate(const SolidBox& a, const SolidBox& b, const double* dc, double eps) {
  // In components, as the clipping kernels (see Polyhedron): it runs once per candidate pair.
  double rel[3][3];  // rel[i][j] = a's axis i · b's axis j
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      rel[i][j] = a.r(0, i) * b.r(0, j) + a.r(1, i) * b.r(1, j) + a.r(2, i) * b.r(2, j);
  for (int i = 0; i < 3; ++i) {  // a's axes
    const double d = a.r(0, i) * dc[0] + a.r(1, i) * dc[1] + a.r(2, i) * dc[2];
    const double rb = std::fabs(rel[i][0]) * b.h[0] + std::fabs(rel[i][1]) * b.h[1] +
                      std::fabs(rel[i][2]) * b.h[2];
    if (std::fabs(d) > a.h[i] + rb + eps) return true;
  }
  for (int j = 0; j < 3; ++j) {  // b's axes
    const double d = b.r(0, j) * dc[0] + b.r(1, j) * dc[1] + b.r(2, j) * dc[2];
    const double ra = std::fabs(rel[0][j]) * a.h[0] + std::fabs(rel[1][j]) * a.h[1] +
                      std::fabs(rel[2][j]) * a.h[2];
    if (std::fabs(d) > b.h[j] + ra + eps) return true;
  }
  return false;
}

double clip_box_by_box(const SolidBox& a, const SolidBox& b) {
  // Coordinates relative to a's centre.
  const double dc[3] = {b.c[0] - a.c[0], b.c[1] - a.c[1], b.c[2] - a.c[2]};
  const double dist = std::sqrt((dc[0] * dc[0] + dc[1] * dc[1]) + dc[2] * dc[2]);
  if (dist >= a.radius + b.radius) return 0.0;
  // A separating face plane means an empty (or, within eps, flat) intersection: volume 0.
  const double eps = kPlaneRelEps * (dist + a.radius + b.radius);
  if (face_axes_separate(a, b, dc, eps)) return 0.0;
  Polyhedron p[2];
  Polyhedron* cur = &p[0];
  Polyhedron* nxt = &p[1];
  cur->nv = 8;
  for (int k = 0; k < 8; ++k)
    for (int c = 0; c < 3; ++c) cur->v[k][c] = a.corner[k][c];
  cur->nf = 6;
  for (int f = 0; f < 6; ++f) {
    cur->face_len[f] = 4;
    for (int k = 0; k < 4; ++k) cur->face[f][k] = kBoxFaces[f][k];
  }
  for (int axis = 0; axis < 3; ++axis) {
    for (int sign = -1; sign <= 1; sign += 2) {
      const double nrm[3] = {sign * b.r(0, axis), sign * b.r(1, axis), sign * b.r(2, axis)};
      const double d = ((nrm[0] * dc[0] + nrm[1] * dc[1]) + nrm[2] * dc[2]) + b.h[axis];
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
  // Default-initialised (new T[]), not value-initialised (std::vector(n)): make() writes every
  // field, and zero-filling the Eigen-holding SolidBox first was 2 % of a 300 x 300 iou_3d.
  std::unique_ptr<Geom[]> ga(new Geom[static_cast<size_t>(n)]);
  std::unique_ptr<Geom[]> gb(new Geom[static_cast<size_t>(m)]);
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
