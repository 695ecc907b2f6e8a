"""Semantic 2D-3D retrieval, SGLoc's coarse stage: which submaps does a query image see, from the image and its
intrinsics only?

- :func:`train_retrieval` (``map_dir, conf``) trains the descriptor network on the map's own views and indexes
  its submaps (``MAP_DIR/retrieval/``);
- :class:`SemanticRetriever` (``SemanticRetriever.load(map_dir).retrieve(image, camera, k=5)``) returns
  ``[(submap_id, score, cam_from_world)]``;
- building blocks: :func:`extract_instances` (2D instances), :func:`make_encoder` (instance encoders),
  :class:`DescriptorNetwork`, :func:`symmetric_info_nce`.
"""

from .batching import Augmentation, batch_2d, batch_3d
from .config import RetrievalConf, make_retrieval_conf
from .encoders import DEFAULT_ENCODER, InstanceEncoder, confs, make_encoder, resolve_encoder_conf
from .instances2d import Instances2D, extract_instances, prepare_image
from .loss import symmetric_info_nce
from .network import DescriptorNetwork, PointCloudEncoder, SceneEncoder
from .retriever import METHODS, Candidate, Query, Retrieval, SemanticRetriever
from .train import describe_images, describe_submaps, recall_at, train_retrieval

__all__ = [
    "Augmentation", "Candidate", "DEFAULT_ENCODER", "DescriptorNetwork", "InstanceEncoder", "Instances2D", "METHODS",
    "PointCloudEncoder", "Query", "RetrievalConf", "Retrieval", "SceneEncoder", "SemanticRetriever", "batch_2d",
    "batch_3d", "confs", "describe_images", "describe_submaps", "extract_instances", "make_encoder",
    "make_retrieval_conf", "prepare_image", "recall_at", "resolve_encoder_conf", "symmetric_info_nce",
    "train_retrieval",
]
