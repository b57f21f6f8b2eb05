"""Shared benchmark helpers: machine stamp, warm timing, the peers' workload scene."""
from __future__ import annotations

import datetime
import os
import platform
import resource
import statistics
import time

import jax
import numpy as np

import jaxshade as js


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where available)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine_stamp() -> str:
    cpu = cpu_model()
    try:
        load = ", load average %.2f %.2f %.2f" % os.getloadavg()
    except OSError:
        load = ""
    return (f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, "
            f"jax {jax.__version__} ({jax.default_backend()}), numpy {np.__version__}, "
            f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, jaxshade compiler options {js.compiler_options()}; "
            f"{datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}{load}")


def warm_ms(fn, *args, repeats: int = 7) -> float:
    """Median wall time in ms over ``repeats`` warm calls (results blocked on)."""
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return 1e3 * statistics.median(ts)


def compile_s(jitted, *args) -> tuple[float, object]:
    """Seconds to lower and compile ``jitted`` for ``args``; returns (seconds, compiled)."""
    t = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return time.perf_counter() - t, compiled


def program_bytes(compiled) -> int:
    """Peak bytes of a compiled program: arguments + outputs + temporaries (XLA's memory analysis)."""
    m = compiled.memory_analysis()
    if m is None:
        return -1
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)


def max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def sphere_scene(subdivisions: int, resolution: int, dtype=np.float32) -> js.Scene:
    """The peers' workload: icosphere of radius 1 with smooth vertex colors, Phong material
    (ka 0.2, kd 0.7, ks 0.5, n 20), three point lights, camera at (0, 0, 3) looking at the
    origin with a 45 degree vertical field of view."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = np.asarray(m.vertices, dtype)
    f = np.asarray(m.faces, np.int32)
    colors = (0.5 + 0.5 * np.stack([v[:, 0], v[:, 1], -v[:, 2]], 1)).clip(0, 1).astype(dtype)
    focal = 1.0
    sensor = 2 * focal * np.tan(np.radians(22.5))
    cam = js.Camera(eye=np.array([0, 0, 3], dtype), target=np.zeros(3, dtype), up=np.array([0, 1, 0], dtype),
                    focal=dtype(focal), sensor=(dtype(sensor), dtype(sensor)), resolution=(resolution, resolution))
    lights = js.PointLights(positions=np.array([[2, 2, 3], [-3, 1, 2], [0, -3, 2]], dtype),
                            intensities=np.array([[0.8, 0.8, 0.8], [0.5, 0.2, 0.2], [0.2, 0.3, 0.6]], dtype))
    mat = js.Material(ka=dtype(0.2), kd=dtype(0.7), ks=dtype(0.5), n=dtype(20.0))
    return js.Scene(mesh=js.Mesh(verts=v, faces=f, colors=colors), camera=cam, lights=lights, material=mat,
                    ambient=dtype(1.0), background=np.ones(3, dtype))


def md_table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def write_report(path: str, title: str, stamp: str, intro: str, table: str) -> str:
    """Write a stamped markdown report (title, machine, intro, table), print it, return its text."""
    text = f"# {title}\n\nMachine: {stamp}\n\n{intro}\n\n{table}\n"
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)
    print(text)
    return text
