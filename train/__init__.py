"""PPO with the shield in the loop, evaluation, the benchmark and the speed benchmark."""
