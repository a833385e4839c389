"""Drake LeafSystems around the networks, so that any diagram can use them."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.framework import LeafSystem, ValueProducer

from drake_recon.errors import InputError
from perception.interaction_net import InteractionNet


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


def point_cloud(points: np.ndarray, normals: np.ndarray) -> PointCloud:
    pc = PointCloud(len(points), Fields(BaseField.kXYZs | BaseField.kNormals))
    pc.mutable_xyzs()[:] = np.asarray(points, np.float32).T
    pc.mutable_normals()[:] = np.asarray(normals, np.float32).T
    return pc
