"""The registry's entry for SAC-Lagrangian and SAC-PID: the shared off-policy agent with
this folder's losses."""

from case_rl.agents.offpolicy import make_agent_with
from case_rl.agents.sac_lag import losses

make_agent = make_agent_with(losses)
