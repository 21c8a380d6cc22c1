"""How to sample, below both the model and the evaluation layer: the per-call :class:`SampleSpec`, the sampler
registry (:mod:`gf.sampling.base`), the ODE solvers (:mod:`gf.sampling.ode`), the samplers on the model's Gaussian
path (:mod:`gf.sampling.path`, with the SDE's coefficients in :mod:`gf.sampling.sde`), the jumps of a two-time
(MeanFlow) model (:mod:`gf.sampling.jump`), a regressor's prediction (:mod:`gf.sampling.regress`), the options several
samplers share (:mod:`gf.sampling.options`) and the time grids (:mod:`gf.sampling.time_grids`).

It imports neither the model (:mod:`gf.module`) nor the evaluation (:mod:`gf.evaluation`).
"""

from gf.sampling import options  # noqa: F401  (declares the shared options first: their order is the rows')
from gf.sampling.base import (COMMON_FIELDS, Option, Sampler, SamplerOptions, SamplingProblem, all_options,
                              get_sampler, option, options_markdown, readers, reads, register_sampler, row_value,
                              sampler_names, spec_field_names, unregister_sampler)
from gf.sampling.ode import ADAPTIVE_METHODS, FIXED_STEP_SOLVERS, Known, ODESolution, odeint
from gf.sampling.path import Denoised, sample_path
from gf.sampling.jump import MeanFlowAncestral, MeanFlowSampler
from gf.sampling.regress import RegressSampler
from gf.sampling.spec import SampleSpec, StepBudget, check_solver, noise_fields, stages_of, steps_for_nfe

__all__ = ["SampleSpec", "StepBudget", "steps_for_nfe", "noise_fields", "stages_of", "check_solver", "Sampler",
           "SamplerOptions", "SamplingProblem", "Option", "option", "register_sampler", "unregister_sampler",
           "get_sampler", "sampler_names", "all_options", "reads", "readers", "spec_field_names", "row_value",
           "options_markdown", "COMMON_FIELDS", "Known", "ODESolution", "odeint", "FIXED_STEP_SOLVERS",
           "ADAPTIVE_METHODS", "Denoised", "sample_path", "MeanFlowSampler", "MeanFlowAncestral", "RegressSampler"]
