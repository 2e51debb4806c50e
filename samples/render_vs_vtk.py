#!/usr/bin/env python3
"""A 10-frame turntable of a store: stereoct (whole process) against VTK (in process).

    .venv/bin/python samples/render_vs_vtk.py STORE [--stereoct target/release/stereoct]
        [--channel fused] [--preset enhanced] [--size 1024x768] [--frames 10] [--runs 5]
        [--backend auto|gpu|cpu ...]

stereoct is timed as a user runs it: `stereoct render STORE --turntable N`, from process
start to exit (store read, quantisation, GPU start-up, N marches, annotation, PNG files).
VTK is timed after loading: the channel is read with zarr-python once, handed to a
vtkSmartVolumeMapper with the transfer function stereoct reports for the same preset
(colormap ends, hidden band, opacity per reference length) and the same sample distance,
and each Render() of an offscreen window is timed until the frame is complete. Runs of the
two alternate, so a slow spell of the machine lands on both. Prints min / median / max.
"""

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import zarr

# EGL needs no X server; without this VTK tries X first and warns.
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
import vtk  # noqa: E402
from vtk.util import numpy_support  # noqa: E402


def stereoct_spec(exe, store, args, out_dir):
    """The spec stereoct renders with (its own preset tables), from one --json run."""
    out = subprocess.run(
        [exe, "render", store, "--channel", args.channel, "--preset", args.preset,
         "--size", args.size, "--out", os.path.join(out_dir, "spec.png"), "--json"],
        check=True, capture_output=True, text=True,
    )
    return json.loads(out.stdout)["spec"]


def time_stereoct(exe, store, args, backend, out_dir):
    cmd = [exe, "render", store, "--channel", args.channel, "--preset", args.preset,
           "--size", args.size, "--turntable", str(args.frames), "--backend", backend,
           "--out", os.path.join(out_dir, "turn.png")]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0


def vtk_scene(store, spec, size):
    """An offscreen window with the channel as a vtkVolume under the spec's look."""
    root = zarr.open_group(store, mode="r")
    z = np.asarray(root[spec["channel"]]["0"][:], dtype=np.float32)  # (z, y, x), mm
    tf = spec["transfer"]
    lo, hi = tf["range_um"]
    um = np.nan_to_num(z * 1000.0, nan=0.0)
    band = tf.get("hidden_band_um")
    if band is not None:
        # NaN is "no data": put it in the hidden band, transparent as in stereoct.
        um[np.isnan(z)] = band[0]
    nz, ny, nx = um.shape
    dx = 0.24
    dz = 0.06
    with open(os.path.join(store, "zarr.json")) as f:
        meta = json.load(f)
    try:
        scale = meta["attributes"]["ome"]["multiscales"][0]["datasets"][0][
            "coordinateTransformations"][0]["scale"]
        dz, dx = scale[0], scale[2]
    except (KeyError, IndexError):
        pass
    img = vtk.vtkImageData()
    img.SetDimensions(nx, ny, nz)
    img.SetSpacing(dx, dx, dz)
    arr = numpy_support.numpy_to_vtk(um.ravel(), deep=True)
    img.GetPointData().SetScalars(arr)

    colors = vtk.vtkColorTransferFunction()
    colors.SetColorSpaceToDiverging()
    colors.AddRGBPoint(lo, 0.230, 0.299, 0.754)
    colors.AddRGBPoint(hi, 0.706, 0.016, 0.150)
    opacity = vtk.vtkPiecewiseFunction()
    a = tf["opacity"]
    if band is None:
        opacity.AddPoint(lo, a)
        opacity.AddPoint(hi, a)
    else:
        c, w = band
        eps = 0.5
        opacity.AddPoint(min(lo, c - w - 1), a)
        opacity.AddPoint(c - w - eps, a)
        opacity.AddPoint(c - w, 0.0)
        opacity.AddPoint(c + w, 0.0)
        opacity.AddPoint(c + w + eps, a)
        opacity.AddPoint(max(hi, c + w + 1), a)
    prop = vtk.vtkVolumeProperty()
    prop.SetColor(colors)
    prop.SetScalarOpacity(opacity)
    prop.SetScalarOpacityUnitDistance(tf["opacity_ref_mm"])
    prop.SetInterpolationTypeToNearest()
    prop.ShadeOff()

    mapper = vtk.vtkSmartVolumeMapper()
    mapper.SetInputData(img)
    mapper.SetAutoAdjustSampleDistances(0)
    # stereoct's step: half a voxel along the fastest axis; for these flat voxels and an
    # oblique view that is at most half a layer.
    mapper.SetSampleDistance(spec["step_fraction"] * dz)
    volume = vtk.vtkVolume()
    volume.SetMapper(mapper)
    volume.SetProperty(prop)

    ren = vtk.vtkRenderer()
    bg = spec["background"]
    ren.SetBackground(bg[0], bg[1], bg[2])
    ren.AddVolume(volume)
    win = vtk.vtkRenderWindow()
    win.SetOffScreenRendering(1)
    w, h = (int(v) for v in size.split("x"))
    win.SetSize(w, h)
    win.AddRenderer(ren)
    cam = ren.GetActiveCamera()
    cam.SetViewUp(0, 0, 1)
    cam.SetFocalPoint(nx * dx / 2, ny * dx / 2, nz * dz / 2)
    # stereoct's camera: azimuth from -Y towards +X, elevation above the platform.
    az = math.radians(spec["camera"]["azimuth_deg"])
    el = math.radians(spec["camera"]["elevation_deg"])
    d = 300.0
    cam.SetPosition(
        nx * dx / 2 - d * math.cos(el) * math.sin(az),
        ny * dx / 2 - d * math.cos(el) * math.cos(az),
        nz * dz / 2 + d * math.sin(el),
    )
    cam.ParallelProjectionOn()
    ren.ResetCamera()
    cam.Zoom(1.25)  # ResetCamera fits the bounding sphere; stereoct fits the box's outline
    win.Render()  # first frame: shader compilation and upload, not timed
    return win, ren


def time_vtk(win, ren, frames):
    cam = ren.GetActiveCamera()
    times = []
    for _ in range(frames):
        cam.Azimuth(360.0 / frames)
        t0 = time.perf_counter()
        win.Render()
        win.WaitForCompletion()
        times.append(time.perf_counter() - t0)
    return times


def spread(v):
    return f"{min(v):.0f} / {statistics.median(v):.0f} / {max(v):.0f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("--stereoct", default="target/release/stereoct")
    ap.add_argument("--channel", default="fused")
    ap.add_argument("--preset", default="enhanced")
    ap.add_argument("--size", default="1024x768")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--png", help="also write VTK's first turntable frame here, to compare")
    ap.add_argument("--backend", action="append", choices=["auto", "gpu", "cpu"],
                    help="stereoct's backend; repeat to time several, interleaved (default auto)")
    args = ap.parse_args()
    backends = args.backend or ["auto"]
    with tempfile.TemporaryDirectory() as out_dir:
        spec = stereoct_spec(args.stereoct, args.store, args, out_dir)
        win, ren = vtk_scene(args.store, spec, args.size)
        if args.png:
            grab = vtk.vtkWindowToImageFilter()
            grab.SetInput(win)
            writer = vtk.vtkPNGWriter()
            writer.SetFileName(args.png)
            writer.SetInputConnection(grab.GetOutputPort())
            writer.Write()
        ours, theirs = {b: [] for b in backends}, []
        for _ in range(args.runs):
            for b in backends:
                ours[b].append(time_stereoct(args.stereoct, args.store, args, b, out_dir) * 1000.0)
            theirs.extend(t * 1000.0 for t in time_vtk(win, ren, args.frames))
    print(f"{args.frames}-frame turntable, {args.channel} {args.preset}, {args.size}, "
          f"{args.runs} runs interleaved; ms as min / median / max")
    print(f"VTK {vtk.vtkVersion.GetVTKVersion()} vtkSmartVolumeMapper, one frame in process: "
          f"{spread(theirs)}")
    for b in backends:
        per_frame = [t / args.frames for t in ours[b]]
        print(f"stereoct --backend {b} turntable, whole process: {spread(ours[b])}")
        print(f"stereoct --backend {b} turntable / {args.frames} frames: {spread(per_frame)}")
        ratio = statistics.median(theirs) / statistics.median(per_frame)
        print(f"VTK frame / stereoct --backend {b} frame (medians): {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
