"""gf: Guided Flows -- classifier-free guidance for flow-matching models (Zheng et al. 2023).

The core, bottom up (``tests/test_layering.py`` checks that no layer imports one above it):

* :mod:`gf.paths` (schedulers, Gaussian paths), :mod:`gf.guidance` (condition dropout, the guided field,
  guidance schedules), :mod:`gf.training` (training-time distributions, loss weighting);
* :mod:`gf.sampling` -- the per-call :class:`~gf.sampling.SampleSpec`, the sampler registry, ODE solvers with exact
  NFE, the path samplers, time grids;
* the model: :mod:`gf.module` (GuidedFlowModule), :mod:`gf.diffusion` (DDPM/DDIM baseline);
* :mod:`gf.evaluation` -- result tables, provenance, sweeps, selection, the task template;
* :mod:`gf.cli` (the ``gf`` command).
"""

__version__ = "0.1.0"
