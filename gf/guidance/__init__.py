"""Guidance: classifier-free guidance's field ``(1 - w) u(x) + w u(x | y)`` (:mod:`gf.guidance.field`; ``w = 1``
unguided, conversions from diffusers' and Meta's scales), autoguidance's ``(1 - w) u_guide(x | y) + w u(x | y)``
(:mod:`gf.guidance.auto`), one weight per condition part (:mod:`gf.guidance.parts`) and guidance schedules ``w(t)`` (:mod:`gf.guidance.schedules`)."""

from gf.guidance.auto import (Autoguided, autoguided_velocity, check_guide, register_guide,  # noqa: F401
                              registered_guide, registered_guides, unregister_guide)

from gf.guidance.field import *  # noqa: F401,F403
from gf.guidance.field import __all__ as _field_all
from gf.guidance.field import CPU_BATCHED_MAX_FLOPS, batch_size_of  # noqa: F401
from gf.guidance.parts import PartGuidance, concat_conditions, part_guided_velocity  # noqa: F401
from gf.guidance.schedules import GuidanceSchedule, guidance_label, parse_guidance, weight_at  # noqa: F401

__all__ = list(_field_all) + ["GuidanceSchedule", "guidance_label", "parse_guidance", "weight_at", "Autoguided",
                              "autoguided_velocity", "check_guide", "register_guide", "registered_guide",
                              "registered_guides", "unregister_guide", "PartGuidance", "part_guided_velocity",
                              "concat_conditions"]
