import sys

from lgrl_trainer.tools.llm_eval import main

sys.exit(main())
