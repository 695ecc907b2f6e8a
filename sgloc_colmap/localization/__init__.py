"""The fine stage and the localizer: candidate filtering, ``pnp`` / ``icomma`` / ``none`` refinement, choice.

``Localizer(map_dir, conf).localize(image, camera, coarse=None) -> dict`` (see :mod:`.localizer`);
:class:`LocalizerConf` and the named presets ``confs`` (see :mod:`.config`); the building blocks
:func:`refine_pnp`, :func:`refine_icomma`, :func:`keep_mask`. ``sgloc_colmap.localize_sfm`` is the hloc-shaped
batch entry point on top.
"""

from .config import REFINE_MODES, IcommaConf, LocalizerConf, confs, make_conf
from .filtering import candidate_psnrs, keep_mask
from .frame import Frame
from .icomma import IcommaResult, refine_icomma
from .localizer import Localizer
from .pnp import PnPResult, refine_pnp

__all__ = ["Frame", "IcommaConf", "IcommaResult", "Localizer", "LocalizerConf", "PnPResult", "REFINE_MODES",
           "candidate_psnrs", "confs", "keep_mask", "make_conf", "refine_icomma", "refine_pnp"]
