"""fitting: recover scene parameters from images, with uncertainties and diagnostics."""

from ._fit import SOLVERS as SOLVERS
from ._fit import LevenbergMarquardt as LevenbergMarquardt
from ._fit import fit as fit
from ._fit import fit_batch as fit_batch
from ._fit import fit_multi as fit_multi
from ._fit import make_solver as make_solver
from ._params import FitError as FitError
from ._params import ParamSpec as ParamSpec
from ._params import ParamView as ParamView
from ._params import available_params as available_params
from ._params import resolve as resolve
from ._profile import Profile as Profile
from ._profile import profile as profile
from ._result import FitResult as FitResult
from ._uncertainty import analyse as analyse
from ._uncertainty import analyse_gram as analyse_gram
