"""gf: Guided Flows -- classifier-free guidance for flow-matching models (Zheng et al. 2023).

Core modules: :mod:`gf.paths` (schedulers, Gaussian paths), :mod:`gf.guidance` (condition dropout,
guided field), :mod:`gf.solvers` (ODE solvers with exact NFE), :mod:`gf.module` (GuidedFlowModule),
:mod:`gf.diffusion` (DDPM/DDIM baseline), :mod:`gf.cli` (the ``gf`` command).
"""

__version__ = "0.1.0"
