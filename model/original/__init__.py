"""The authors' released AiRLoc weights (aleksispi/airloc): a converter, not an agent.

`model.original.release` reads the release's state dicts and writes the product's own
checkpoints (`airloc checkpoint import-original`); what they convert to is played by the
ordinary agents in model/agents. The converter's names are re-exported here, so
`from model import original; original.convert(...)` works. (`model.agents.original`, its old
home, is the same module as `model.original.release`.)
"""

from model.original.release import (  # noqa: F401
    LICENCE_NOTE, ORIGINAL_POSITION, PREPROCESSING, REFERENCE_NORM_MEAN, REFERENCE_NORM_STD, RELEASE_FILES,
    REPOSITORY, REPOSITORY_URL, Converted, OriginalFormatError, agent_config, agent_conventions, check_against,
    checked_unet, convert, dataset_stats, differences, embedder_config_of, file_sha256, identify,
    read_state_dict, resolve, unet_config_of,
)
