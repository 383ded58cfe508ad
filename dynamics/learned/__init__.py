"""The learned model: E small MLPs as one tensor (nn, training), the uncertainty models behind one
protocol (models), the rehearsal buffer and its selection strategies (buffers), the online learner and
the paper's replay protocol (online), learning points from measurements (targets), and the presets
that build a learner (presets)."""

# registers the physics and evidence models beside the plain three
from . import evidence as _evidence  # noqa: E402, F401
from . import physics as _physics  # noqa: E402, F401
