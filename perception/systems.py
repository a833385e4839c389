"""Drake LeafSystems around the networks, so that any diagram can use them."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from pydrake.systems.framework import Diagram, DiagramBuilder

from drake_recon.errors import InputError
from perception.completion_net import CompletionNet, complete_part
from perception.interaction_net import InteractionNet
from perception.segmentation_data import ScanPair
from perception.segmentation_net import MOTION_DIM, VOTE_DRAWS, SegmentationNet


class InteractionSystem(LeafSystem):
    """Point cloud (normalised frame, with normals) in; interactability I (N,) and proposed pull
    directions (N, 3) out. The network runs once per new cloud (a cache entry on the input)."""

    def __init__(self, net: InteractionNet):
        super().__init__()
        self.net = net
        self.cloud = self.DeclareAbstractInputPort("point_cloud", AbstractValue.Make(PointCloud(0)))
        prediction = self.DeclareCacheEntry(
            "prediction", ValueProducer(allocate=Value[object]((np.zeros(0), np.zeros((0, 3)))).Clone, calc=self._predict),
            {self.input_port_ticket(self.cloud.get_index())})
        self.DeclareAbstractOutputPort("interactability", lambda: Value[object](np.zeros(0)),
                                       lambda c, out: out.set_value(prediction.Eval(c)[0]), {prediction.ticket()})
        self.DeclareAbstractOutputPort("directions", lambda: Value[object](np.zeros((0, 3))),
                                       lambda c, out: out.set_value(prediction.Eval(c)[1]), {prediction.ticket()})

    def _predict(self, context, value) -> None:
        cloud = self.cloud.Eval(context)
        if not cloud.has_normals():
            raise InputError("the interaction system needs a point cloud with normals")
        value.set_value(self.net.predict(cloud.xyzs().T, cloud.normals().T))


class SegmentationSystem(LeafSystem):
    """C0 and C1 (whole scans in the normalised frame, with normals) and the motion vector M in;
    labels of every point of C0 (static / moving) and of C1 (static / moving / revealed interior)
    out, voted over ``draws`` draws of 4,096 points (``SegmentationNet.label_scans``). The network
    runs once per new input (a cache entry on the three ports). Seeded, so the same input gives
    the same labels."""

    def __init__(self, net: SegmentationNet, draws: int = VOTE_DRAWS, seed: int = 0):
        super().__init__()
        self.net, self.draws, self.seed = net, draws, seed
        self.start = self.DeclareAbstractInputPort("start_cloud", AbstractValue.Make(PointCloud(0)))
        self.end = self.DeclareAbstractInputPort("end_cloud", AbstractValue.Make(PointCloud(0)))
        self.motion = self.DeclareVectorInputPort("motion", BasicVector(MOTION_DIM))
        prediction = self.DeclareCacheEntry(
            "prediction", ValueProducer(allocate=Value[object]((np.zeros(0, int), np.zeros(0, int))).Clone, calc=self._predict),
            {self.input_port_ticket(p.get_index()) for p in (self.start, self.end, self.motion)})
        self.DeclareAbstractOutputPort("start_labels", lambda: Value[object](np.zeros(0, int)),
                                       lambda c, out: out.set_value(prediction.Eval(c)[0]), {prediction.ticket()})
        self.DeclareAbstractOutputPort("end_labels", lambda: Value[object](np.zeros(0, int)),
                                       lambda c, out: out.set_value(prediction.Eval(c)[1]), {prediction.ticket()})

    def _predict(self, context, value) -> None:
        start, end = self.start.Eval(context), self.end.Eval(context)
        if not (start.has_normals() and end.has_normals()):
            raise InputError("the segmentation system needs point clouds with normals")
        pair = ScanPair(start.xyzs().T, start.normals().T, end.xyzs().T, end.normals().T, np.asarray(self.motion.Eval(context)))
        value.set_value(self.net.label_scans(pair, np.random.default_rng(self.seed), self.draws))


class CompletionSystem(LeafSystem):
    """A part's partial cloud (normalised frame; its scan normals, when set, let a moving part's completion
    leave out what lies inside its material) and its motion vector M (zeros for the static body) in; the
    completed cloud (N, 3) and how it was made (the network, or the fallback for a degenerate cloud) out.
    Seeded, so the same input gives the same cloud."""

    def __init__(self, net: CompletionNet, seed: int = 0):
        super().__init__()
        self.net, self.seed = net, seed
        self.partial = self.DeclareAbstractInputPort("partial_cloud", AbstractValue.Make(PointCloud(0)))
        self.motion = self.DeclareVectorInputPort("motion", BasicVector(MOTION_DIM))
        prediction = self.DeclareCacheEntry(
            "prediction", ValueProducer(allocate=Value[object]((np.zeros((0, 3)), "")).Clone, calc=self._predict),
            {self.input_port_ticket(p.get_index()) for p in (self.partial, self.motion)})
        self.DeclareAbstractOutputPort("completed", lambda: Value[object](np.zeros((0, 3))),
                                       lambda c, out: out.set_value(prediction.Eval(c)[0]), {prediction.ticket()})
        self.DeclareAbstractOutputPort("how", lambda: Value[object](""),
                                       lambda c, out: out.set_value(prediction.Eval(c)[1]), {prediction.ticket()})

    def _predict(self, context, value) -> None:
        cloud = self.partial.Eval(context)
        normals = cloud.normals().T if cloud.has_normals() and np.any(cloud.normals()) else None
        motion = np.asarray(self.motion.Eval(context))
        value.set_value(complete_part(self.net, cloud.xyzs().T, motion, np.random.default_rng(self.seed), normals))


def perception_diagram(interaction: InteractionNet, segmentation: SegmentationNet, completion: CompletionNet) -> Diagram:
    """The three networks in one diagram. Inputs are exported as SYSTEM_PORT (both segmentation and
    completion take a ``motion``), outputs under their own names."""
    builder = DiagramBuilder()
    for name, system in (("interaction", InteractionSystem(interaction)), ("segmentation", SegmentationSystem(segmentation)),
                         ("completion", CompletionSystem(completion))):
        builder.AddNamedSystem(name, system)
        for i in range(system.num_input_ports()):
            builder.ExportInput(system.get_input_port(i), f"{name}_{system.get_input_port(i).get_name()}")
        for i in range(system.num_output_ports()):
            builder.ExportOutput(system.get_output_port(i), system.get_output_port(i).get_name())
    return builder.Build()


def point_cloud(points: np.ndarray, normals: np.ndarray) -> PointCloud:
    pc = PointCloud(len(points), Fields(BaseField.kXYZs | BaseField.kNormals))
    pc.mutable_xyzs()[:] = np.asarray(points, np.float32).T
    pc.mutable_normals()[:] = np.asarray(normals, np.float32).T
    return pc
