"""The fine stage and the localizer: candidate filtering, ``pnp`` / ``icomma`` / ``none`` refinement, choice.

``Localizer(map_dir, conf).localize(image, camera, coarse=None) -> Localization`` (see :mod:`.localizer`, records
in :mod:`.records`);
:class:`LocalizerConf` and the named presets ``PRESETS`` (see :mod:`.config`); the building blocks
:func:`refine_pnp`, :func:`refine_icomma`, :func:`keep_mask` and the photo finish :func:`finish_with_photos`;
a query's entry of the batch logs :class:`QueryLog`; sequences: :class:`Tracker` (``sgloc track``);
``sgloc_colmap.batch`` runs batches on top, and
``sgloc_colmap.localize_sfm`` is the hloc-shaped entry point.
"""

from .config import PHOTOS_PRESET, PRESETS, REFINE_MODES, IcommaConf, LocalizerConf, make_conf
from .filtering import candidate_psnrs, keep_mask
from .frame import Frame
from .icomma import IcommaResult, refine_icomma
from .localizer import Localizer
from .photos import PhotoResult, ReferencePhotos, associate_points3D, finish_with_photos, photo_correspondences
from .pnp import PnPResult, refine_pnp
from .records import Localization, PoseCandidate, QueryLog
from .tracker import TrackConf, TrackedLocalization, Tracker, make_track_conf

__all__ = ["Frame", "IcommaConf", "IcommaResult", "Localization", "Localizer", "LocalizerConf", "PhotoResult",
           "PnPResult", "PoseCandidate", "QueryLog", "PHOTOS_PRESET",
           "PRESETS", "REFINE_MODES", "ReferencePhotos", "associate_points3D", "candidate_psnrs", "finish_with_photos",
           "keep_mask", "make_conf", "make_track_conf", "photo_correspondences", "refine_icomma", "refine_pnp",
           "TrackConf", "TrackedLocalization", "Tracker"]
