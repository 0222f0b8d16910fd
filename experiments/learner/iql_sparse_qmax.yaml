# iql_sparse.yaml with the Q-maximising actor (train/iql.py, `iql_actor: qmax`): the actor
# maximises the learned Q at the batch's states, with a behaviour-cloning term on the task's own
# rows only (TD3+BC's normalised form, alpha 2.5), so no task's actor imitates another task's
# actions; IQL's critic and value learning are unchanged.
base: iql_sparse.yaml
iql_actor: qmax
iql_qmax_alpha: 2.5
