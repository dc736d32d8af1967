"""Formation controllers behind one interface (see controllers.base), and their registry."""

from formation_control.controllers.base import FormationController, ParameterError
from formation_control.controllers.dit_smc import DitSmc, DitSmcNdob, SmoothDitSmcNdob
from formation_control.controllers.smc import Smc, SmcNdob
from formation_control.controllers.super_twisting import SuperTwisting

CONTROLLERS = {cls.name: cls for cls in (DitSmcNdob, DitSmc, Smc, SmcNdob, SuperTwisting,
                                         SmoothDitSmcNdob)}

__all__ = ['CONTROLLERS', 'FormationController', 'ParameterError', 'make_controller']


def make_controller(kind, period, r, params=None, a_max=float('inf'), beta_max=float('inf')):
    """Build the controller named ``kind`` (a key of CONTROLLERS); ParameterError if invalid."""
    if kind not in CONTROLLERS:
        raise ParameterError('controller', f'unknown controller {kind!r} '
                                           f'(known: {", ".join(CONTROLLERS)})')
    return CONTROLLERS[kind](period, r, params, a_max=a_max, beta_max=beta_max)
