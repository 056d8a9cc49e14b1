"""``python -m service`` is ``travmap``."""

import sys

from service.cli import main
from service.runtime.children import watch_parent

# Started by a travmap command (demo, soak, bench): end when that parent ends.
watch_parent()
sys.exit(main())
