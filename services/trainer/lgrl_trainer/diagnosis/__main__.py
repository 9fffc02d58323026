import sys

from lgrl_trainer.tools.diagnosis import main

sys.exit(main())
