"""Reading the info / db-info pickles with errors that name the file."""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any, Union


def load_pickle(path: Union[str, Path], expected_type: type = object) -> Any:
    """Load an info / db-info pickle; a truncated or foreign file is a one-line ValueError naming it."""
    try:
        with open(path, "rb") as f:
            data = pickle.load(f)
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError, AttributeError, ImportError) as err:
        raise ValueError(f"info file {path} is not a readable pickle ({type(err).__name__}: {err}); "
                         f"re-create it with create_kitti_infos / create_waymo_infos") from None
    if not isinstance(data, expected_type):
        raise ValueError(f"info file {path} holds a {type(data).__name__}, expected a {expected_type.__name__}")
    return data
