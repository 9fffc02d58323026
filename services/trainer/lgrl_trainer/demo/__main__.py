import sys

from lgrl_trainer.tools.demo import main

sys.exit(main())
