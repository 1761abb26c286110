"""The registry's entry for TD3-Lagrangian and TD3-PID: the shared off-policy agent with
this folder's losses."""

from case_rl.agents.offpolicy import make_agent_with
from case_rl.agents.td3_lag import losses

make_agent = make_agent_with(losses)
