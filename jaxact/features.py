"""The one place for feature keys and image normalisation constants (SO-101 joint names come from jaxact.so101).

Keys and units are LeRobot's: joint positions in degrees for the five arm joints, 0-100 for the gripper.
"""

from jaxact import so101

OBS_STATE = "observation.state"
ACTION = "action"
ACTION_IS_PAD = "action_is_pad"
IMAGE_PREFIX = "observation.images."
CAMERA_TOP = IMAGE_PREFIX + "top"
CAMERA_WRIST = IMAGE_PREFIX + "wrist"

# Columns LeRobot adds to every dataset (meta/info.json "features").
DEFAULT_FEATURE_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")

# SO-101 joint names and the names of the state/action vector entries as LeRobot's SO-101 follower records them
# ("shoulder_pan.pos", ...), from the one SO-101 description (jaxact.so101).
SO101_JOINT_NAMES = so101.JOINT_NAMES
SO101_MOTOR_FEATURE_NAMES = so101.MOTOR_FEATURE_NAMES

# torchvision's ImageNet statistics (RGB, images in [0, 1]).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def camera_name(image_key: str) -> str:
    """'observation.images.top' -> 'top'."""
    return image_key[len(IMAGE_PREFIX):] if image_key.startswith(IMAGE_PREFIX) else image_key
