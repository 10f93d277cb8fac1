"""The objects of the synthetic scenes: composite shapes in their canonical frame.

Every object is built in its canonical frame (SPEC §2: +X front, +Y left, +Z up)
from axis-aligned boxes and cylinders whose union exactly fills the object's box
(so `size` is the tight box):

  chair    seat + 4 legs + back at -X (front = +X)
  table    top + 4 legs (180-degree symmetric)
  sofa     base + back at -X + two arms
  car      body + cabin set back towards -X (hood at +X) + 4 wheels
  mug      Z cylinder + C-shaped handle on +Y
  monitor  foot + neck at the back + screen panel, dark display facing +X
  laptop   base + open lid at -X, keyboard facing +X
  books    cover block + page block (longest edge Z, shortest X)
  box      one textured box
  bottle   body + shoulder + neck cylinders (Z symmetric)
  bowl     foot + body cylinders (Z symmetric)
  can      body + rim cylinders (Z symmetric)
"""

import dataclasses

import numpy as np

CATEGORIES = ("chair", "car", "mug", "table", "sofa", "monitor", "books", "box", "bottle",
              "bowl", "can", "laptop")


@dataclasses.dataclass
class Part:
  """One primitive in the object frame: an axis-aligned box or a cylinder."""
  kind: str  # "box" | "cyl".
  centre: np.ndarray  # (3,)
  half: np.ndarray  # box: (3,) half extents; cyl: (radius, half length, 0).
  axis: int = 2  # Cylinder axis (0 = X, 1 = Y, 2 = Z).
  colour: int = 0  # Index into the object's palette.


def _box(lo, hi, colour=0) -> Part:
  lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
  return Part("box", (lo + hi) / 2, (hi - lo) / 2, colour=colour)


def _cyl(centre, radius, half_length, axis=2, colour=0) -> Part:
  return Part("cyl", np.asarray(centre, np.float64), np.asarray([radius, half_length, 0.0]),
              axis=axis, colour=colour)


def uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
  """One draw in `[lo, hi)` as a Python float (every sampler of the scenes draws so)."""
  return float(rng.uniform(lo, hi))


# Each sampler returns (size (3,), parts); parts fill the box [-size/2, size/2].


def _legs(x, y, z0, z1, t, colour):
  return [_box([sx * x - (t if sx > 0 else 0), sy * y - (t if sy > 0 else 0), z0],
               [sx * x + (0 if sx > 0 else t), sy * y + (0 if sy > 0 else t), z1], colour)
          for sx in (-1, 1) for sy in (-1, 1)]


def _chair(rng, regime):
  s = np.array([uniform(rng, .42, .6), uniform(rng, .4, .55), uniform(rng, .75, 1.0)])
  x, y, z = s / 2
  seat0, seat1 = -z + uniform(rng, .4, .5) * s[2], -z + uniform(rng, .5, .56) * s[2]
  t = uniform(rng, .03, .05)
  back = uniform(rng, .05, .09)
  return s, ([_box([-x, -y, seat0], [x, y, seat1], 0),
              _box([-x, -y, seat1], [-x + back, y, z], 0)] + _legs(x, y, -z, seat0, t, 1))


def _table(rng, regime):
  s = np.array([uniform(rng, .6, 1.6), uniform(rng, .6, 1.0), uniform(rng, .65, .8)])
  x, y, z = s / 2
  top = uniform(rng, .03, .07)
  return s, ([_box([-x, -y, z - top], [x, y, z], 0)]
             + _legs(x, y, -z, z - top, uniform(rng, .04, .08), 1))


def _sofa(rng, regime):
  s = np.array([uniform(rng, .8, 1.0), uniform(rng, 1.5, 2.2), uniform(rng, .75, .95)])
  x, y, z = s / 2
  base, back = uniform(rng, .4, .5) * s[2], uniform(rng, .2, .3) * s[0]
  arm, arm_h = uniform(rng, .1, .2), uniform(rng, .6, .7) * s[2]
  return s, [_box([-x, -y, -z], [x, y, -z + base], 0),
             _box([-x, -y, -z + base], [-x + back, y, z], 0),
             _box([-x + back, -y, -z + base], [x, -y + arm, -z + arm_h], 1),
             _box([-x + back, y - arm, -z + base], [x, y, -z + arm_h], 1)]


def _car(rng, regime):
  s = np.array([uniform(rng, 3.8, 4.8), uniform(rng, 1.6, 1.9), uniform(rng, 1.35, 1.6)])
  x, y, z = s / 2
  r = uniform(rng, .3, .36)
  body0, body1 = -z + r * 0.8, -z + uniform(rng, .5, .6) * s[2]
  # The cabin is set back from +X.
  cab0, cab1 = -x + uniform(rng, .12, .2) * s[0], x - uniform(rng, .33, .42) * s[0]
  wheel_w = uniform(rng, .18, .24)
  wheels = [_cyl([sx * (x - uniform(rng, .18, .22) * s[0]), sy * (y - wheel_w / 2), -z + r], r,
                 wheel_w / 2, axis=1, colour=2) for sx in (-1, 1) for sy in (-1, 1)]
  cabin = _box([cab0, -y + .12, body1], [cab1, y - .12, z], 1)
  return s, [_box([-x, -y + .02, body0], [x, y - .02, body1], 0), cabin] + wheels


def _mug(rng, regime):
  radius, handle, h = uniform(rng, .035, .05), uniform(rng, .022, .035), uniform(rng, .08, .11)
  s = np.array([2 * radius, 2 * radius + handle, h])
  x, y, z = s / 2
  t, hz = uniform(rng, .006, .01), uniform(rng, .25, .35) * h
  cy = -y + radius
  e = cy + radius * 0.7  # The handle starts inside the body wall.
  return s, [_cyl([0, cy, 0], radius, z, 2, 0), _box([-t / 2, y - t, -hz], [t / 2, y, hz], 1),
             _box([-t / 2, e, hz - t], [t / 2, y, hz], 1),
             _box([-t / 2, e, -hz], [t / 2, y, -hz + t], 1)]


def _monitor(rng, regime):
  s = np.array([uniform(rng, .16, .24), uniform(rng, .45, .7), uniform(rng, .35, .5)])
  x, y, z = s / 2
  panel0 = -z + uniform(rng, .25, .35) * s[2]
  px0, px1 = -x + .35 * s[0], -x + .6 * s[0]
  return s, [_box([-x, -y * .4, -z], [x, y * .4, -z + .015], 1),
             _box([-x + .2 * s[0], -.03, -z], [-x + .35 * s[0], .03, panel0 + .05], 1),
             _box([px0, -y, panel0], [px1, y, z], 1),
             _box([px1, -y * .94, panel0 + .02 * s[2]], [px1 + .01, y * .94, z - .02 * s[2]], 2)]


def _laptop(rng, regime):
  s = np.array([uniform(rng, .22, .28), uniform(rng, .3, .37), uniform(rng, .2, .26)])
  x, y, z = s / 2
  t, lid = uniform(rng, .015, .025), uniform(rng, .008, .012)
  return s, [_box([-x, -y, -z], [x, y, -z + t], 0), _box([-x, -y, -z + t], [-x + lid, y, z], 0),
             _box([-x + .3 * s[0], -y * .85, -z + t], [x * .8, y * .85, -z + t + .002], 2)]


def _books(rng, regime):
  s = np.sort(np.array([uniform(rng, .02, .06), uniform(rng, .13, .2), uniform(rng, .2, .3)]))
  x, y, z = s / 2
  c = uniform(rng, .003, .006)
  return s, [_box([-x, -y, -z], [x, -y + 2 * c, z], 0),
             _box([-x + c, -y + 2 * c, -z + c], [x - c, y, z - c], 2),
             _box([-x, -y, -z], [x, y, -z + c], 0), _box([-x, -y, z - c], [x, y, z], 0)]


def _boxobj(rng, regime):
  lo, hi = {"tabletop": (.06, .3), "room": (.25, .8), "street": (.4, 1.2)}[regime]
  return rng.uniform(lo, hi, 3), None  # Filled below.


def _bottle(rng, regime):
  radius, h = uniform(rng, .03, .045), uniform(rng, .2, .32)
  s = np.array([2 * radius, 2 * radius, h])
  z = h / 2
  b1, s1 = -z + uniform(rng, .55, .65) * h, -z + uniform(rng, .72, .8) * h
  return s, [_cyl([0, 0, (-z + b1) / 2], radius, (b1 + z) / 2, 2, 0),
             _cyl([0, 0, (b1 + s1) / 2], .65 * radius, (s1 - b1) / 2, 2, 0),
             _cyl([0, 0, (s1 + z) / 2], .3 * radius, (z - s1) / 2, 2, 1)]


def _bowl(rng, regime):
  radius, h = uniform(rng, .06, .1), uniform(rng, .05, .09)
  z = h / 2
  f = -z + .25 * h
  return np.array([2 * radius, 2 * radius, h]), [
      _cyl([0, 0, (-z + f) / 2], .55 * radius, (f + z) / 2, 2, 1),
      _cyl([0, 0, (f + z) / 2], radius, (z - f) / 2, 2, 0)]


def _can(rng, regime):
  radius, h = uniform(rng, .03, .035), uniform(rng, .1, .13)
  z = h / 2
  return np.array([2 * radius, 2 * radius, h]), [
      _cyl([0, 0, -.005], radius, z - .005, 2, 0), _cyl([0, 0, z - .005], .9 * radius, .005, 2, 1)]


_SHAPES = {"chair": _chair, "table": _table, "sofa": _sofa, "car": _car, "mug": _mug,
           "monitor": _monitor, "laptop": _laptop, "books": _books, "box": _boxobj,
           "bottle": _bottle, "bowl": _bowl, "can": _can}


def sample_shape(rng: np.random.Generator, category: str, regime: str = "room"):
  """`(size (3,), parts)` of a random instance of `category` in its canonical frame."""
  size, parts = _SHAPES[category](rng, regime)
  if parts is None:
    parts = [_box(-size / 2, size / 2, 0)]
  return np.asarray(size, np.float64), parts


