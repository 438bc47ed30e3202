"""The parameter protocol of a simulated vehicle: PARAM_REQUEST_LIST, PARAM_REQUEST_READ and
PARAM_SET, answered with PARAM_VALUE, over its :class:`~sim_bridge.params.SimParams`; values
encoded bytewise (PX4) or cast to float (ArduPilot). A requested list goes out in bursts with
the link's streams (:mod:`sim_bridge.mavlink_streams`)."""

from __future__ import annotations

import math
import os
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # for any mavutil import after us: MAVLink 2 framing

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402  (after MAVLINK20)

from companion.mavparam import decode_param_value, encode_param_value  # noqa: E402
from sim_bridge.mavlink_transport import SEVERITY_CRITICAL, SEVERITY_INFO, Link  # noqa: E402
from sim_bridge.params import ParamError, ParamType  # noqa: E402

MAV = mavlink2


class ParamProtocol:
    """The parameter handlers of a vehicle's endpoint (mixed into
    :class:`~sim_bridge.mavlink_link.VehicleEndpoint`).

    Uses the endpoint's ``params``, ``_px4`` and ``_for_me``.
    """

    def param_value(self, mav: MAV.MAVLink, name: str) -> Any:
        spec = self.params.spec(name)
        value = self.params[name]
        return mav.param_value_encode(
            name.encode("ascii"),
            encode_param_value(value, spec.type, bytewise=self._px4),
            int(spec.type),
            len(self.params),
            self.params.index(name),
        )

    def _on_param_request_list(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        link.param_queue = list(range(len(self.params)))

    def _on_param_request_read(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        try:
            if msg.param_index >= 0:
                name = self.params.name_at(msg.param_index)
            else:
                name = msg.param_id
                self.params.spec(name)
        except ParamError:
            link.reject("unknown_param")  # PX4 does not answer
            return
        link.send(self.param_value(link.mav, name))

    def _on_param_set(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        name = msg.param_id
        if name not in self.params:
            link.reject("unknown_param")
            link.statustext(f"[pm] unknown param: {name}", SEVERITY_INFO, key="pmunknown")
            return
        spec = self.params.spec(name)
        if self._px4:
            if msg.param_type != int(spec.type):  # PX4: no echo on a type mismatch
                link.reject("param_type_mismatch")
                link.statustext(
                    f"[pm] param types mismatch param: {name}", SEVERITY_CRITICAL, key="pmtype"
                )
                return
            value = decode_param_value(msg.param_value, spec.type, bytewise=True)
        else:  # ArduPilot casts whatever arrives to its own type
            value = msg.param_value
            if spec.type != ParamType.REAL32 and math.isfinite(value):
                value = int(round(value))
        try:
            self.params.set(name, value)
        except ParamError as exc:
            link.reject("param_rejected", str(exc))
        link.send(self.param_value(link.mav, name))  # the stored value (unchanged if refused)
