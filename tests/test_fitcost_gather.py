"""The 8-lane warps' gather instruction (``GATHER8W`` in kernels/fit_level.cl: AVX2's gather where
the CPU has it, in ``fit_level_robust`` and in ``fit_level`` at vector width 8; issue 12, the fit's
cost) loads the same pixels as the lane-by-lane loads of ``-DNO_HW_GATHER``: the same fits, bit
for bit. (Each build is held to the numpy loop by tests/test_opencl.py and tests/test_fit_speed.py.)"""

from __future__ import annotations

import numpy as np
import pytest

from pyengine.aam import fit
from pyengine.aam import model as M

from .test_fit import held_out, perturb, trained
from .test_fitcost_stage import assert_same_levels
from .test_opencl import needs_cl


def _fits(fc: fit.Fitter, vw: int, options: tuple[str, ...], images, shapes):
    kern = fit.CLKernels(fc.kernels.ctx, fc.kernels.queue)
    kern.level_vw, kern.level_options = vw, options
    order = list(reversed(range(len(fc.levels))))
    top = len(fc.levels) - 1
    plan = [(fc.data[li].device, fc._level_args(li), fc._transfers[li]) for li in order]
    per_face, origins = fc._level_images(images, shapes)
    c = fc.project(top, M.to_level(shapes - origins[:, None, :], fc.levels[top].image_scale))
    return kern.fit_levels(plan, [[pf[li] for li in order] for pf in per_face], c, np.zeros(len(images), bool))


@needs_cl
@pytest.mark.parametrize("robust,vw", [("tukey", 16), ("huber", 8), (None, 8)])
def test_gather_instruction_gives_the_lane_by_lane_fits(robust, vw):
    model = trained()
    imgs, truths = held_out()
    rng = np.random.default_rng(21)
    shapes = np.stack([perturb(model, s, rng, 0.10, 10.0, 0.08) for s in truths])
    fc = fit.Fitter(model, backend="opencl", robust=robust)
    got = _fits(fc, vw, (), imgs, shapes)
    want = _fits(fc, vw, ("-DNO_HW_GATHER",), imgs, shapes)
    assert sum(int(r.iterations.sum()) for r in got) > 2 * len(imgs)  # the faces did iterate
    assert_same_levels(got, want, robust)
