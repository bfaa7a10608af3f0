"""Make tests/data/mc_step.npz: Monte Carlo reflectance images of lights on both sides of a step.

Run from the repository root (134 s on 2 shared CPU cores with PoCL OpenCL, niced)::

    PYTHONPATH=workflow/scripts nice -n 10 .venv/bin/python tests/data/make_mc_step.py

Options: ``--photons N`` (per light, default 1000000), ``--seed S`` (default 20261213),
``--output PATH``, ``--quick`` (20000 photons, to try it out; writes nothing unless --output is given),
``--absorbing``: the top layer absorbing (ABSORBING_TOP, reduced albedo 0.94), written to
``mc_step_absorbing.npz``::

    PYTHONPATH=workflow/scripts nice -n 10 .venv/bin/python tests/data/make_mc_step.py --absorbing

The volume. A block LATERAL_MM x LATERAL_MM wide and THICKNESS_MM deep of two grey materials
(isotropic scattering, eta = 1.5, the same in every channel): a top layer TOP (sigma_s' 2,
sigma_a 0.02 mm^-1; with ``--absorbing`` ABSORBING_TOP, sigma_s' 1.9, sigma_a 0.12 mm^-1) that is
THIN_MM deep where x < 0 and THICK_MM deep where x >= 0, over a
BASE (sigma_s' 1, sigma_a 0.005 mm^-1) down to the bottom. Air above (Fresnel reflection),
a black index-matched backing below, and black index-matched sides (MCX absorbing faces)
LATERAL_MM / 2 from the step. Coordinates: x across the step (the step at x = 0), y along it,
z down from the top face; the top face is cut into 1 mm pixels with edges on whole mm.

The lights. Each light is unit power entering one pixel uniformly (an MCX planar source,
normal incidence, the entry Fresnel loss excluded), the pixel centred at (x, y) =
(LIGHTS_X[k], 0.5): on both sides of the step, next to it and away from it. MCX records every
photon leaving the top face with its exit position and partial path lengths; its weight is
exp(-sum sigma_a L). The image of a light is the weight leaving each pixel of the
(2 WINDOW + 1)^2 pixels around the lit one, per unit area (mm^-2, the normalisation of
:func:`sssfab.diffusion.reference.point_response`), and its standard error is the per-photon one
(launched photons are independent and each leaves at most once).

Keys of the npz: ``images``, ``images_stderr`` [n_lights, 2W+1, 2W+1] (mm^-2; row dy + W, column
dx + W is the pixel offset (dy, dx) from the lit pixel); ``totals``, ``totals_stderr``
[n_lights] (fraction of the entering power leaving the top, all pixels); ``lights_x_mm``
[n_lights] (centre of the lit pixel; y = 0.5); ``window``; ``pixel_mm`` (1); ``voxel_mm`` (1,
MCX's cubic voxel: every interface lies on voxel faces); ``lateral_mm``, ``thickness_mm``,
``thin_mm``, ``thick_mm``; ``top``, ``base``: (sigma_a, sigma_s') mm^-1; ``eta``;
``n_photons`` (per light); ``seed`` (light k runs with the MCX seed derived from (seed, k));
``runtime_s`` [n_lights]; ``software`` (pmcxcl version and OpenCL device).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from sssfab import montecarlo, opencl_runtime
from sssfab.io import atomic_path

ETA = 1.5
TOP = (0.02, 2.0)  # sigma_a, sigma_s' (mm^-1)
ABSORBING_TOP = (0.12, 1.9)
BASE = (0.005, 1.0)
THIN_MM, THICK_MM, THICKNESS_MM = 1.0, 3.0, 10.0
LATERAL_MM = 60.0
VOXEL_MM = 1.0
PIXEL_MM = 1.0  # the image pixels; their edges lie on voxel faces
WINDOW = 7
LIGHTS_X = np.array([-4.5, -1.5, -0.5, 0.5, 1.5, 4.5])


def step_volume() -> np.ndarray:
    """MCX labels [x, y, z] (1 = TOP, 2 = BASE) with the step at the lateral centre."""
    n_lateral, n_z = round(LATERAL_MM / VOXEL_MM), round(THICKNESS_MM / VOXEL_MM)
    x = (np.arange(n_lateral) + 0.5) * VOXEL_MM - LATERAL_MM / 2
    z = (np.arange(n_z) + 0.5) * VOXEL_MM
    top_depth = np.where(x < 0, THIN_MM, THICK_MM)
    labels = np.where(z[None, :] < top_depth[:, None], 1, 2).astype(np.uint8)
    return np.ascontiguousarray(np.broadcast_to(labels[:, None, :], (n_lateral, n_lateral, n_z)))


def simulate_light(light_x: float, n_photons: int, seed: int, light: int, top=TOP) -> dict:
    """Image, total and their standard errors of one light (module docstring)."""
    pmcxcl = opencl_runtime.load_pmcxcl()
    side = 2 * WINDOW + 1
    edges_x = light_x + np.arange(-WINDOW - 0.5, WINDOW + 1.0)
    edges_y = 0.5 + np.arange(-WINDOW - 0.5, WINDOW + 1.0)
    sums, squares = np.zeros((side, side)), np.zeros((side, side))
    top_w = top_w2 = 0.0
    done, run, runtime = 0, 0, 0.0
    while done < n_photons:
        batch = min(montecarlo.MAX_PHOTONS_PER_RUN, n_photons - done)
        cfg = montecarlo._mcx_config(np.array([top[0], BASE[0]]), np.array([top[1], BASE[1]]),
                                   np.array([THIN_MM, THICKNESS_MM - THIN_MM]), ETA, VOXEL_MM, LATERAL_MM, batch,
                                   montecarlo._mcx_seed(seed, light, run), False)
        corner = LATERAL_MM / 2 + light_x - 0.5
        cfg.update({
            "vol": step_volume(),
            "srctype": "planar",
            "srcpos": [corner / VOXEL_MM, (LATERAL_MM / 2) / VOXEL_MM, 0.0],
            "srcparam1": [1.0 / VOXEL_MM, 0.0, 0.0, 0.0],
            "srcparam2": [0.0, 1.0 / VOXEL_MM, 0.0, 0.0],
            "bc": "aaraaa001001",  # -x -y -z +x +y +z: absorbing, absorbing, Fresnel (air), ...; detect top and bottom
        })
        start = time.perf_counter()
        with opencl_runtime.captured_output() as log:
            try:
                result = pmcxcl.run(cfg)
            except Exception as error:  # pmcxcl raises plain exceptions with MCX's message
                raise RuntimeError(f"MCX failed ({error}). Output:\n{log.text[-3000:]}") from error
        runtime += time.perf_counter() - start
        detp = np.asarray(result["detp"], dtype=np.float32)
        detp = detp[:, np.lexsort(detp)]  # canonical order: the same sums whatever the thread timing
        weight = np.exp(-(np.array([top[0], BASE[0]])[:, None] * detp[:2].astype(float) * VOXEL_MM).sum(axis=0))
        x = detp[2].astype(float) * VOXEL_MM - LATERAL_MM / 2
        y = detp[3].astype(float) * VOXEL_MM - LATERAL_MM / 2
        top = detp[4] < 0.5
        counts, _, _ = np.histogram2d(y[top], x[top], bins=(edges_y, edges_x), weights=weight[top])
        counts2, _, _ = np.histogram2d(y[top], x[top], bins=(edges_y, edges_x), weights=weight[top] ** 2)
        sums += counts
        squares += counts2
        top_w += float(weight[top].sum())
        top_w2 += float(np.square(weight[top]).sum())
        done += batch
        run += 1
    image, image_err = montecarlo._mean_and_stderr(sums, squares, n_photons)
    total, total_err = montecarlo._mean_and_stderr(top_w, top_w2, n_photons)
    return {"image": image / PIXEL_MM**2, "image_stderr": image_err / PIXEL_MM**2, "total": float(total),
            "total_stderr": float(total_err), "runtime_s": runtime}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--photons", type=int, default=1_000_000)
    parser.add_argument("--seed", type=int, default=20261213)
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--absorbing", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.photons = 20_000
    top, name = (ABSORBING_TOP, "mc_step_absorbing.npz") if args.absorbing else (TOP, "mc_step.npz")
    output = args.output or (None if args.quick else Path(__file__).with_name(name))
    start = time.perf_counter()
    results = []
    for light, light_x in enumerate(LIGHTS_X):
        result = simulate_light(float(light_x), args.photons, args.seed, light, top)
        image, err = result["image"], result["image_stderr"]
        heavy = image**2 >= 0.01 * np.sort((image**2).ravel())[-2]  # pixels near the lit one that carry the weight
        heavy[WINDOW, WINDOW] = False
        print(f"light at x = {light_x:+.1f} mm: total {result['total']:.4f} +- {result['total_stderr']:.1e}, "
              f"lit pixel {image[WINDOW, WINDOW]:.4f} mm^-2, worst relative error of the {int(heavy.sum())} "
              f"pixels with >= 1% of the largest off-lit weight {np.max(err[heavy] / image[heavy]):.3f}, "
              f"MCX {result['runtime_s']:.0f} s", flush=True)
        results.append(result)
    pmcxcl = opencl_runtime.load_pmcxcl()
    with opencl_runtime.captured_output():  # both print MCX's banner
        version, devices = pmcxcl.version(), pmcxcl.gpuinfo()
    data = {
        "images": np.stack([r["image"] for r in results]),
        "images_stderr": np.stack([r["image_stderr"] for r in results]),
        "totals": np.array([r["total"] for r in results]),
        "totals_stderr": np.array([r["total_stderr"] for r in results]),
        "lights_x_mm": LIGHTS_X, "window": np.int64(WINDOW), "pixel_mm": np.float64(PIXEL_MM),
        "voxel_mm": np.float64(VOXEL_MM), "lateral_mm": np.float64(LATERAL_MM),
        "thickness_mm": np.float64(THICKNESS_MM), "thin_mm": np.float64(THIN_MM), "thick_mm": np.float64(THICK_MM),
        "top": np.array(top), "base": np.array(BASE), "eta": np.float64(ETA),
        "n_photons": np.int64(args.photons), "seed": np.int64(args.seed),
        "runtime_s": np.array([r["runtime_s"] for r in results]),
        "software": np.array(f"pmcxcl {version} on {devices[0]['name']}; tests/data/make_mc_step.py"),
    }
    print(f"total {time.perf_counter() - start:.0f} s")
    if output is not None:
        with atomic_path(output) as temporary:
            np.savez_compressed(temporary, **data)
        print(f"wrote {output} ({output.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
