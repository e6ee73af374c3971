"""Reinforcement learning on the gymnax-style environments: PPO (ppo.py, environment-agnostic) and the RL
example on GridEnv / SimEnv with its comparison against the exact solution (example.py)."""
