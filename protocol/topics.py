"""Run-log topics that never go on the mesh: ``local/{vehicle}/{name}`` (defined once here).

Every process records wire messages under their Zenoh keys (``protocol/keys.py``) and
everything else under ``local/...``. A vehicle's local records (``agent/feed.py`` has
which of them are core inputs and what they drive):

====================  ===========  =====================================================
name                  direction    payload
====================  ===========  =====================================================
``own_state``         input        VehicleState from the own autopilot
``bearing``           input        Bearing of a real DoA driver
``dropout``           input        ``{"active": bool}``
``mission``           input        Mission handed to the core (mesh or on-disk cache)
``pose``              input        ``{"stale": bool}`` the autopilot link went stale / fresh
``step``              input        ``{"t_ns": ns}``
``step_out``          output       index, released, applied, dropout, rejected per step
``drop``              output       ``{"sender", "filter", "reason", "kind"}`` refused gossip
``reject``            output       ``{"key", "kind", "error", "size"}`` bad payloads
``mission_applied``   output       ``{"mission_id", "version", "t_ns"}`` the switch step
``liveliness``        output       ``{"key", "alive"}``
``peer``              output       a real outage seen by ``protocol/peers.py`` (its names)
``transport``         output       a Zenoh session opened / closed (``protocol/peers.py``)
``lost_link``         output       the lost-link action started / ended (``agent/lostlink.py``)
``autopilot_reboot``  output       ``{"reboots": n}`` the autopilot's clock went back
``refused``           output       a command or message refused (``agent/security.py``)
``config``            (replay)     what the core runs with of the vehicle config, at start
                                   (``agent.config.core_document``)
====================  ===========  =====================================================

The base station's own: ``local/liveliness``, ``local/rejected``, ``local/base`` (and
``local/peer``, ``local/transport`` as above).
"""

from __future__ import annotations

LOCAL_STEP = "step"
LOCAL_OWN_STATE = "own_state"
LOCAL_BEARING = "bearing"
LOCAL_DROPOUT = "dropout"
LOCAL_MISSION = "mission"
LOCAL_POSE = "pose"
LOCAL_STEP_OUT = "step_out"
LOCAL_DROP = "drop"
LOCAL_REJECT = "reject"
LOCAL_MISSION_APPLIED = "mission_applied"
LOCAL_LIVELINESS = "liveliness"
LOCAL_CONFIG = "config"
LOCAL_AUTOPILOT_REBOOT = "autopilot_reboot"
#: The base station's local topics.
BASE_LIVELINESS = "local/liveliness"
BASE_REJECTED = "local/rejected"
BASE_EVENTS = "local/base"


def local_topic(vehicle: str, name: str) -> str:
    """Topic of a local (never on the mesh) record of ``vehicle``."""
    return f"local/{vehicle}/{name}"
