"""Exact oriented 3D IoU (`geometry.boxes.iou_3d`): pairs/s, and `iou_3d_matrix` on N x M.

  python bench/iou_3d.py [--pairs=500] [--matrix=16,64] [--json=FILE] [--quick]

Pairs: random overlapping box pairs (B = A with its centre moved by N(0, 0.25 size), turned by a
random rotation of up to 60 degrees and resized by U(0.7, 1.3); pairs with zero IoU redrawn).
Reference: SciPy, the same exact volume by `HalfspaceIntersection` (interior point from
`linprog`, the Chebyshev centre) + `ConvexHull(...).volume` (Qhull), timed on the same pairs;
the table gives both rates, their ratio (ours time / reference time) and the max |IoU diff|.

Matrix: a scene of N ground-truth boxes on a 2 m grid (so some neighbours overlap) against N
perturbed predictions, `iou_3d_matrix(gt, pred)` (bounding-sphere rejection, then exact IoU on
the close pairs): ms per call, pairs/s over all N^2 and over the exact (close) ones.
"""

import time
import types

from absl import flags

import benchlib


def define_flags() -> types.SimpleNamespace:
  return types.SimpleNamespace(
      pairs=flags.DEFINE_integer("pairs", 500, "Random overlapping box pairs."),
      matrix=flags.DEFINE_string("matrix", "16,64", "Comma-separated N of the N x N matrices."),
      repeats=flags.DEFINE_integer("repeats", 3, "Timed runs of each row."),
      json=flags.DEFINE_string("json", None, "Write the results here."),
      quick=flags.DEFINE_bool("quick", False, "20 pairs, one 4 x 4 matrix, one repeat (tests)."))


def random_rotations(rng, n):
  import numpy as np  # pylint: disable=g-import-not-at-top
  from scipy.spatial.transform import Rotation  # pylint: disable=g-import-not-at-top
  return Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix().astype(np.float64)


def perturb(rng, rot, t, size, max_angle=1.0472):  # up to 60 degrees
  import numpy as np  # pylint: disable=g-import-not-at-top
  from scipy.spatial.transform import Rotation  # pylint: disable=g-import-not-at-top
  n = len(t)
  axis = rng.normal(size=(n, 3))
  axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
  turn = Rotation.from_rotvec(axis * rng.uniform(0, max_angle, (n, 1))).as_matrix()
  return (turn @ rot, t + rng.normal(0, 0.25, (n, 3)) * size, size * rng.uniform(0.7, 1.3, (n, 3)))


def scipy_iou(ra, ta, sa, rb, tb, sb):
  """Exact IoU by half-space intersection (Qhull)."""
  import numpy as np  # pylint: disable=g-import-not-at-top
  from scipy.optimize import linprog  # pylint: disable=g-import-not-at-top
  from scipy.spatial import ConvexHull, HalfspaceIntersection  # pylint: disable=g-import-not-at-top

  def halfspaces(r, t, s):
    normals = np.concatenate([r.T, -r.T])  # rows: +axis_k, -axis_k
    offsets = np.concatenate([r.T @ t + s / 2, -(r.T @ t) + s / 2])
    return np.concatenate([normals, -offsets[:, None]], 1)  # A x + b <= 0

  hs = np.concatenate([halfspaces(ra, ta, sa), halfspaces(rb, tb, sb)])
  norm = np.linalg.norm(hs[:, :3], axis=1, keepdims=True)
  # Chebyshev centre: max y s.t. A x + y |A| <= -b.
  res = linprog(np.array([0, 0, 0, -1.0]), A_ub=np.hstack([hs[:, :3], norm]), b_ub=-hs[:, 3],
                bounds=[(None, None)] * 3 + [(0, None)], method="highs")
  if not res.success or res.x[3] <= 1e-12:
    return 0.0
  inter = ConvexHull(HalfspaceIntersection(hs, res.x[:3]).intersections).volume
  va, vb = np.prod(sa), np.prod(sb)
  return inter / (va + vb - inter)


def main(args):
  if args.quick:
    args.pairs, args.matrix, args.repeats = 20, "4", 1
  benchlib.add_repo_to_path()
  import numpy as np  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.geometry import boxes  # pylint: disable=g-import-not-at-top

  rng = np.random.default_rng(0)
  pairs = []
  while len(pairs) < args.pairs:
    n = args.pairs
    ra = random_rotations(rng, n)
    ta = rng.uniform(-3, 3, (n, 3))
    sa = rng.uniform(0.5, 2.0, (n, 3))
    rb, tb, sb = perturb(rng, ra, ta, sa)
    for i in range(n):
      if len(pairs) < args.pairs and boxes.iou_3d(ra[i], ta[i], sa[i], rb[i], tb[i], sb[i]) > 0:
        pairs.append((ra[i], ta[i], sa[i], rb[i], tb[i], sb[i]))

  def timed(fn):
    best, values = None, None
    for _ in range(args.repeats):
      t = time.perf_counter()
      values = [fn(*p) for p in pairs]
      dt = time.perf_counter() - t
      best = dt if best is None else min(best, dt)
    return best, np.asarray(values)

  ours_s, ours = timed(boxes.iou_3d)
  ref_s, ref = timed(scipy_iou)
  rows = [{"what": "iou_3d (ours, vertices + hull)", "pairs": len(pairs), "ms": 1e3 * ours_s,
           "pairs/s": len(pairs) / ours_s, "ratio_vs_ref": ours_s / ref_s},
          {"what": "SciPy HalfspaceIntersection+ConvexHull", "pairs": len(pairs), "ms": 1e3 * ref_s,
           "pairs/s": len(pairs) / ref_s, "ratio_vs_ref": 1.0}]
  max_diff = float(np.abs(ours - ref).max())
  result = {"pairs": len(pairs), "ours_s": ours_s, "reference_s": ref_s, "ratio": ours_s / ref_s,
            "pairs_per_s": len(pairs) / ours_s, "reference_pairs_per_s": len(pairs) / ref_s,
            "max_abs_iou_diff": max_diff, "mean_iou": float(ours.mean()), "matrix": {}}

  for n in [int(v) for v in args.matrix.split(",") if v]:
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * 2.0
    t = np.concatenate([grid, rng.uniform(5, 6, (n, 1))], 1)
    gt = {"rotation": random_rotations(rng, n), "translation": t,
          "size": rng.uniform(0.5, 2.5, (n, 3))}
    pr, pt, ps = perturb(rng, gt["rotation"], gt["translation"], gt["size"])
    pred = {"rotation": pr, "translation": pt, "size": ps}
    best = None
    for _ in range(args.repeats):
      t0 = time.perf_counter()
      mat = boxes.iou_3d_matrix(gt, pred)
      dt = time.perf_counter() - t0
      best = dt if best is None else min(best, dt)
    reach = (np.linalg.norm(gt["size"], axis=-1)[:, None] + np.linalg.norm(ps, axis=-1)[None]) / 2
    close = int((np.linalg.norm(t[:, None] - pt[None], axis=-1) < reach).sum())
    rows.append({"what": f"iou_3d_matrix {n}x{n} ({close} close, {int((mat > 0).sum())} > 0)",
                 "pairs": n * n, "ms": 1e3 * best, "pairs/s": n * n / best,
                 "ratio_vs_ref": ""})
    result["matrix"][str(n)] = {"s": best, "pairs_per_s": n * n / best, "close_pairs": close,
                                "exact_pairs_per_s": close / best}
  benchlib.print_table(rows, title=f"Exact 3D IoU (max |ours - SciPy| = {max_diff:.2e} over "
                       f"{len(pairs)} overlapping pairs, mean IoU {ours.mean():.3f})")
  result["rows"] = rows
  result["machine"] = benchlib.machine_info(("numpy", "scipy"))
  benchlib.write_json(args.json, result)
  return result


if __name__ == "__main__":
  benchlib.run(main, define_flags)
