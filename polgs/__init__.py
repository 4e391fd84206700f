"""polgs: polarimetric Gaussian-surfel reconstruction (PolGS) on Dr.Jit.

The core package. It knows nothing of Mitsuba: it holds the dataset format, the Stokes algebra,
the rasterizer, the pBRDF, the model, the trainer, meshing, metrics and the `polgs` CLI.
From Python: `from polgs.api import FitConfig, fit, evaluate` (polgs/api.py; the commands are thin layers
over these calls; `polgs.fit` and `polgs.evaluate` are the modules of the trainer and the evaluation).
"""

__version__ = "0.1.0"
