"""Old home of the release converter, which is not an agent: it lives in model/original/.

Importing `model.agents.original` gives the module `model.original.release` itself (the same
object, private names and monkeypatching included), for code written against the old path.
"""

import sys

from model.original import release as _release

sys.modules[__name__] = _release
