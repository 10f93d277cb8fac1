"""tf.data input pipeline: prepared OmniNOCS TFDS dataset -> fixed-shape batches.

Flow (per process): TFDS by name (`config.data.name`, `config.data.data_dir`)
-> `tfds.split_for_jax_process` -> [train: deterministic per-epoch shuffle]
-> decode -> augment -> resize/pad to `config.input.image_size` -> per-object
targets -> batch -> `sharding.make_global_batch` (done by the caller, who owns the mesh).

Geometry of one example (all exact, SPEC §2 half-pixel convention):

  * base scale `s0 = image_size / max(H, W)` (the whole image fits the square
    canvas), times a random `s_aug ~ U(config.input.scale_range)` in training
    (paper appendix C.1; 1 in eval);
  * the image is resized to `(nh, nw) = round(s H), round(s W)`, so the exact
    per-axis scales are `sx = nw / W`, `sy = nh / H` and the intrinsics become
    `geometry.scale_intrinsics(K, sx, sy)`;
  * if the resized image exceeds the canvas (only when `s_aug > 1`), a random
    window at integer offset `(ox, oy)` is kept and `cx, cy` shift by
    `-ox, -oy`; otherwise the image sits at the top-left corner of the canvas
    (zero padding right/bottom, no shift);
  * boxes map as `x -> sx x - ox`, `y -> sy y - oy`, then are clipped to the
    visible image region; objects whose box is narrower or shorter than
    `targets.MIN_BOX_SIZE` (1 pixel), or whose centre is behind the camera, are
    dropped (counted in `iterator.stats`);
  * a frame with more usable objects than `config.input.max_instances` trains
    on another subset of them every epoch (`selection_keys`: every object
    within `ceil(N / max_instances)` epochs). The eval pipeline holds
    `eval_max_instances` boxes per example instead (by default every box of
    the largest frame of the split, so every GT box is predicted and scored);
    with a smaller explicit `config.eval.max_instances` it keeps the first
    ones in file order (the rest counted as `truncated_objects`).

Per-object targets on the `S x S` RoI grid (`S = 2 * config.model.roi_size`)
at `geometry.roi_grid_centers(box, S)`: each cell centre is mapped back to
the released maps (map pixel `(i, j)` is centred at `d (j + .5), d (i + .5)`),
and

  * `mask`, `mask_valid`, the instance id and the NOCS valid flag use the
    NEAREST map pixel (the one containing the cell centre);
  * `nocs` is the bilinear interpolation of the four surrounding map pixels,
    renormalised over those that are valid NOCS of this object (so values of
    other objects, the background or unknown pixels never leak in);
    `nocs_valid` is the nearest pixel's validity, so it agrees with `mask`.

Decoding, resizing and the targets (`targets.compute_targets_tf`) are TF graph
ops: the tf.data map runs without the GIL.

The batch dict (what `create_train_iterator` / `create_eval_iterator` yield and
the model, losses and eval loop consume; NumPy arrays of this process's `B`
examples, made global by the caller; `R = config.input.max_instances`,
`S = 2 * config.model.roi_size`):

    image          (B, H, W, 3) float32 in [0, 1], H = W = image_size (padding = 0)
    intrinsics     (B, 4) float32 [fx, fy, cx, cy] of the model input
    image_valid    (B,) bool, False for the examples that pad the last eval batch
    nocs_per_axis  (B,) bool: the example's subset has per-axis NOCS maps (the
                   targets `nocs` are in the run's `config.data.nocs_normalization`)
    map_subsample  (B,) bool: the example's maps are "subsample"-aligned
    boxes          (B, R, 4) float32 query boxes x1, y1, x2, y2, model-input pixels
    box_valid      (B, R) bool, False for padded instances
    category       (B, R) int32 `data.categories.category_id` (OTHER_ID: not in the table)
    object_id      (B, R) int32 release object id
    nocs           (B, R, S, S, 3) float32 GT NOCS in [0, 1] on the RoI grid
    nocs_valid     (B, R, S, S) bool: the cell's pixel is valid NOCS of this object
    mask           (B, R, S, S) float32 {0, 1} GT instance mask on the RoI grid
    mask_valid     (B, R, S, S) bool: not unknown, and the object has a mask
    size           (B, R, 3) float32 metres along object X, Y, Z
    rotation       (B, R, 3, 3) float32 egocentric, object -> camera
    rotation_allo  (B, R, 3, 3) float32 allocentric (ray through the projected centre)
    translation    (B, R, 3) float32 box centre, metres, camera frame
    centroid_2d    (B, R, 2) float32 projected 3D centre, model-input pixels
    frame_id       (B,) bytes, host only (`HOST_KEYS`), not sent to devices

Determinism and resumption: every random draw is a stateless function of
`(config.seed, global example index)`, and the training order is a per-epoch
shuffle seeded by `(config.seed, epoch)`. So the stream is a pure function of
the position, and `InputIterator.get_state()` (`{"examples": n}`, a JSON-able
dict for Orbax) plus `set_state()` resume exactly: the rebuilt pipeline starts
at epoch `n // N` and skips `n % N` still-encoded records (no decoding).

Modules: `settings` (`Params`, read from the config), `targets` (per-object targets),
`augmentation` (one example: augmentation, object selection,
`prepare_example`), `pipeline` (tf.data datasets, `InputIterator`, the factories), `prepare`
(`ensure_dataset`: builds the TFDS dataset when absent). The names below are the API.
"""

# pylint: disable=g-importing-member
from nocsformer_jax.input_pipeline.augmentation import (
    augmentation_params,
    prepare_example,
    selection_keys,
)
from nocsformer_jax.input_pipeline.pipeline import (
    HOST_KEYS,
    InputIterator,
    create_eval_iterator,
    create_train_iterator,
    encoded_decoders,
    dataset_builder,
    eval_dataset,
    eval_max_instances,
    eval_read_config,
    max_objects_per_frame,
    process_split,
    raw_eval_examples,
    read_config,
    train_dataset,
    with_data_conventions,
)
from nocsformer_jax.input_pipeline.prepare import (
    BUILDER_MODULE,
    build_command,
    ensure_dataset,
    split_dataset_name,
)
from nocsformer_jax.input_pipeline.settings import (
    Params,
)
from nocsformer_jax.input_pipeline.targets import (
    MIN_BOX_SIZE,
    NOCS_MAX,
    UNKNOWN_ID,
    compute_targets_tf,
    target_signature,
)
