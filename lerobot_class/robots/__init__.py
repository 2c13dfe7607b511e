"""LeRobot hardware-side plugins: the FetchPush simulator as a `Robot`, its scripted expert as a `Teleoperator`.

Only the configs are imported here (registering `--robot.type=fetch_push_sim` and `--teleop.type=fetch_push_expert`
costs no simulator import). LeRobot's `make_robot_from_config` / `make_teleoperator_from_config` find the device
classes by naming convention: `FetchPushSimConfig` in `config_fetch_push_sim` -> `FetchPushSim` in
`fetch_push_sim`, `FetchPushExpertTeleopConfig` in `config_expert_teleop` -> `FetchPushExpertTeleop` in
`expert_teleop`; those modules (mujoco, gymnasium-robotics) load only when a device is made.
"""

from .config_expert_teleop import FetchPushExpertTeleopConfig
from .config_fetch_push_sim import FetchPushSimConfig

__all__ = ["FetchPushExpertTeleopConfig", "FetchPushSimConfig"]
