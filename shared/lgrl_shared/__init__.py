"""LGRL shared package: wire schemas, subgoal grammar, vocabulary, EnvDescription."""
