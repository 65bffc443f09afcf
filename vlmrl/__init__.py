"""vlmrl: safe-driving RL with vision-language-model rewards. Importing it registers `vlmrl/Driving-v0`."""

import gymnasium

gymnasium.register(id="vlmrl/Driving-v0", entry_point="vlmrl.worlds:make_env")
