"""The built-in stages, grouped by phase (see ARCHITECTURE.md's graph).

Each stage lives in a file named after it inside its phase package, with its private helpers
beside it; `stages/common/` holds what several phases share. `BUILTIN` lists the modules that
register the built-in stages, in graph order; the engine imports them (and the
`wristflow.plugins` entry points) on first use.
"""

BUILTIN = (
    "stages.demo.scene",
    "stages.io.decode",
    "stages.splat.splat",
    "stages.io.camera",
    "stages.geometry.landmarks",
    "stages.geometry.depth",
    "stages.geometry.place",
    "stages.geometry.track",
    "stages.geometry.pose",
    "stages.splat.render",
    "stages.geometry.occlude",
    "stages.geometry.preview",
    "stages.enhance.decompose",
    "stages.enhance.normals",
    "stages.enhance.regions",
    "stages.enhance.relight",
    "stages.enhance.shadow",
    "stages.enhance.srgb",
    "stages.enhance.diffusion",
    "stages.demo.oracle",
    "stages.enhance.datagen",
    "stages.temporal.smooth_bracelet",
    "stages.temporal.smooth_shadow",
    "stages.temporal.blend",
    "stages.io.encode",
    "stages.evaluate.scores",
    "stages.evaluate.metrics",
)
