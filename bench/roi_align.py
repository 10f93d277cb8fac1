"""RoIAlign: ours (`models.roi_align`, separable interpolation matmuls) vs `tf.image.crop_and_resize`.

  python bench/roi_align.py [--case=synthetic|paper|all] [--repeats=5] [--threads=N]
                            [--json=FILE] [--quick]

Same features and boxes for both. With sampling ratio 1 our output cell (i, j) is one bilinear
sample at the cell centre, feature coordinate `y1 * scale - 0.5 + (i + 0.5) * h / S`; that is
`tf.image.crop_and_resize` (bilinear, crop_size S) with the normalised box
`[(y1' + 0.5 h/S) / (H - 1), ..., (y1' + (S - 0.5) h/S) / (H - 1), ...]`, and the two coincide
exactly while every sample lies inside [0, H-1] (the boxes are drawn so; the boundary rules
differ outside). The table checks the agreement (max |diff|) and reports ms, RoI cells/s and
bilinear samples/s (cells x r^2) of:

  ours r=1 fwd          models.roi_align.roi_align(sampling_ratio=1) jitted, as the model calls
                        it (precision=None)
  tf crop_and_resize    the reference (eager TF op, forward only)
  ours r=2 fwd / fwd+bwd  the model's setting (trunk.ROI_SAMPLING_RATIO); backward w.r.t. features
  gather r=2 fwd / fwd+bwd  an alternative formulation (2 row gathers per sample, then 2 column
                        gathers) with the same semantics, checked equal to ours; a candidate
                        optimisation (cost R*S*r*(W + S)*C instead of R*S*H*W*C multiply-adds)

Cases: `synthetic` = a DPT map of the synthetic config's size at a 168 px input
(8, 96, 96, 64), 6 boxes, S 14, scale 96/168; `paper` = (1, 512, 512, 512), 16 boxes, S 28,
scale 512/896.
"""

import types

from absl import flags

import benchlib

CASES = {
    # name: (batch, H(=W), C, boxes, S, image size)
    "synthetic": (8, 96, 64, 6, 14, 168),
    "paper": (1, 512, 512, 16, 28, 896),
    "quick": (2, 24, 16, 4, 7, 42),
}


def define_flags() -> types.SimpleNamespace:
  defined = types.SimpleNamespace(
      case=flags.DEFINE_enum("case", "all", ["synthetic", "paper", "all"], "Shapes to time."),
      repeats=flags.DEFINE_integer("repeats", 5, "Timed runs of each implementation."),
      threads=flags.DEFINE_integer("threads", 0, "CPUs for both frameworks (0: all)."),
      host_malloc=benchlib.define_host_malloc_flag(),
      json=flags.DEFINE_string("json", None, "Write the results here."),
      quick=flags.DEFINE_bool("quick", False, "The quick case only, 2 repeats (tests)."))
  flags.declare_key_flag("host_malloc")
  return defined


def gather_roi_align(features, boxes, output_size, spatial_scale, sampling_ratio):
  """RoIAlign (aligned, fixed sampling ratio) by gathers; same semantics as models.roi_align."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  _, height, width, _ = features.shape
  s, r = output_size, sampling_ratio
  b = boxes.astype(jnp.float32) * spatial_scale - 0.5
  sub = (jnp.arange(s, dtype=jnp.float32)[:, None]
         + (jnp.arange(r, dtype=jnp.float32)[None, :] + 0.5) / r).reshape(-1)  # (S r,)

  def axis(start, end, size):
    coord = start[..., None] + sub * ((end - start)[..., None] / s)  # (B, R, S r)
    valid = (coord >= -1.0) & (coord <= size)
    coord = jnp.clip(coord, 0.0, size - 1)
    low = jnp.floor(coord)
    frac = coord - low
    low = low.astype(jnp.int32)
    high = jnp.minimum(low + 1, size - 1)
    scale = valid.astype(jnp.float32) / r  # The 1/r of the sample average, per axis.
    return low, high, (1.0 - frac) * scale, frac * scale

  ylo, yhi, wyl, wyh = axis(b[..., 1], b[..., 3], height)
  xlo, xhi, wxl, wxh = axis(b[..., 0], b[..., 2], width)
  dt = features.dtype
  nb, nr = boxes.shape[:2]

  def rows_of(f, lo, hi, wl, wh):  # f (H, W, C); lo.. (R, S r) -> (R, S, W, C)
    out = wl[..., None, None].astype(dt) * f[lo] + wh[..., None, None].astype(dt) * f[hi]
    return out.reshape(nr, s, r, *f.shape[1:]).sum(axis=2)

  rows = jax.vmap(rows_of)(features, ylo, yhi, wyl, wyh)  # (B, R, S, W, C)

  def cols_of(g, lo, hi, wl, wh):  # g (S, W, C); lo.. (S r,) -> (S, S, C)
    out = wl[None, :, None].astype(dt) * g[:, lo] + wh[None, :, None].astype(dt) * g[:, hi]
    return out.reshape(s, s, r, g.shape[-1]).sum(axis=2)

  return jax.vmap(jax.vmap(cols_of))(rows, xlo, xhi, wxl, wxh)  # (B, R, S, S, C)


def run_case(name, repeats):
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.models import roi_align as ra  # pylint: disable=g-import-not-at-top

  nb, size, ch, nr, s, image = CASES[name]
  scale = size / image
  rng = np.random.default_rng(0)
  feats = rng.normal(size=(nb, size, size, ch)).astype(np.float32)
  # Boxes (image px) whose sample points stay inside [0.5, size - 1.5] feature px.
  lo_f = rng.uniform(0.5, 0.5 * size, (nb, nr, 2))
  ext = rng.uniform(0.2 * size, 0.45 * size, (nb, nr, 2))
  hi_f = np.minimum(lo_f + ext, size - 1.5)
  boxes_f = np.concatenate([lo_f, hi_f], -1)  # feature coordinates (after the -0.5 shift)
  boxes = ((boxes_f + 0.5) / scale).astype(np.float32)  # x1, y1, x2, y2 in image pixels

  # tf boxes: [y1, x1, y2, x2] normalised by (H - 1), so tf's samples are our r=1 cell centres.
  def tf_coord(start, end):
    length = end - start
    return (start + 0.5 * length / s) / (size - 1), (start + (s - 0.5) * length / s) / (size - 1)
  ty1, ty2 = tf_coord(boxes_f[..., 1], boxes_f[..., 3])
  tx1, tx2 = tf_coord(boxes_f[..., 0], boxes_f[..., 2])
  tf_boxes = tf.constant(np.stack([ty1, tx1, ty2, tx2], -1).reshape(-1, 4), tf.float32)
  tf_index = tf.constant(np.repeat(np.arange(nb), nr), tf.int32)
  tf_feats = tf.constant(feats)

  def run_tf():
    return tf.image.crop_and_resize(tf_feats, tf_boxes, tf_index, (s, s), method="bilinear").numpy()

  jf, jb = jnp.asarray(feats), jnp.asarray(boxes)

  def ours(r):
    return jax.jit(lambda f, bx: ra.roi_align(f, bx, s, scale, r, precision=None))

  def gather(r):
    return jax.jit(lambda f, bx: gather_roi_align(f, bx, s, scale, r))

  def fwd_bwd(fn):
    return jax.jit(jax.value_and_grad(lambda f, bx: jnp.sum(fn(f, bx) ** 2)))

  ours1, ours2, gather2 = ours(1), ours(2), gather(2)
  ours2_fb, gather2_fb = fwd_bwd(ours2), fwd_bwd(gather2)
  ref = run_tf().reshape(nb, nr, s, s, ch)
  agree_tf = float(np.abs(np.asarray(ours1(jf, jb)) - ref).max())
  exact = ra.roi_align(jf, jb, s, scale, 2)  # HIGHEST precision
  agree_gather = float(jnp.abs(gather2(jf, jb) - exact).max())
  grad_diff = float(jnp.abs(ours2_fb(jf, jb)[1] - gather2_fb(jf, jb)[1]).max())

  block = jax.block_until_ready
  fns = {
      "ours r=1 fwd": (1, lambda: block(ours1(jf, jb))),
      "tf crop_and_resize": (1, run_tf),
      "ours r=2 fwd": (2, lambda: block(ours2(jf, jb))),
      "gather r=2 fwd": (2, lambda: block(gather2(jf, jb))),
      "ours r=2 fwd+bwd": (2, lambda: block(ours2_fb(jf, jb))),
      "gather r=2 fwd+bwd": (2, lambda: block(gather2_fb(jf, jb))),
  }
  stats = benchlib.interleaved({k: v[1] for k, v in fns.items()}, repeats, warmup=1)
  cells = nb * nr * s * s
  ref_s = stats["tf crop_and_resize"]["median_s"]
  rows = []
  for k, (r, _) in fns.items():
    t = stats[k]["median_s"]
    rows.append({"case": name, "impl": k, "ms": 1e3 * t, "cells/s": cells / t,
                 "samples/s": cells * r * r / t,
                 "ratio_vs_tf": t / ref_s if k in ("ours r=1 fwd", "tf crop_and_resize") else ""})
  info = {"features": [nb, size, size, ch], "boxes": nr, "output_size": s, "spatial_scale": scale,
          "max_abs_diff_ours_r1_vs_tf": agree_tf, "max_abs_diff_gather_vs_ours_r2": agree_gather,
          "max_abs_diff_grad_gather_vs_ours_r2": grad_diff,
          "ours_s": stats["ours r=1 fwd"]["median_s"], "reference_s": ref_s,
          "ratio": stats["ours r=1 fwd"]["median_s"] / ref_s,
          "gather_speedup_fwd_r2": stats["ours r=2 fwd"]["median_s"] / stats["gather r=2 fwd"]["median_s"],
          "gather_speedup_fwd_bwd_r2": (stats["ours r=2 fwd+bwd"]["median_s"]
                                        / stats["gather r=2 fwd+bwd"]["median_s"]),
          "rows": rows}
  return info


def main(args):
  if args.quick:
    args.repeats = 2
  threads = benchlib.limit_threads(args.threads)
  host_malloc = benchlib.apply_host_malloc(args.host_malloc)
  benchlib.add_repo_to_path()
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  tf.config.threading.set_intra_op_parallelism_threads(threads)
  tf.config.threading.set_inter_op_parallelism_threads(1)
  cases = ["quick"] if args.quick else (["synthetic", "paper"] if args.case == "all" else [args.case])
  result = {"cases": {}, "threads": threads, "repeats": args.repeats,
            "host_malloc": host_malloc, "machine": benchlib.machine_info(("tensorflow",))}
  rows = []
  for name in cases:
    info = run_case(name, args.repeats)
    result["cases"][name] = info
    rows += info["rows"]
    print(f"{name}: features {info['features']}, {info['boxes']} boxes, S {info['output_size']}: "
          f"max|ours r=1 - tf| = {info['max_abs_diff_ours_r1_vs_tf']:.2e}, "
          f"max|gather - ours| r=2 = {info['max_abs_diff_gather_vs_ours_r2']:.2e} "
          f"(grad {info['max_abs_diff_grad_gather_vs_ours_r2']:.2e})")
  benchlib.print_table(rows, title=f"RoIAlign, {threads} thread(s)")
  first = result["cases"][cases[0]]
  result.update({k: first[k] for k in ("ours_s", "reference_s", "ratio")})
  benchlib.write_json(args.json, result)
  return result


if __name__ == "__main__":
  benchlib.run(main, define_flags)
