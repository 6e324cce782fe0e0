# TorchRL's MultiSyncCollector: collector.workers processes (spawned), each stepping env.num_envs courses;
# every rollout stacks all workers' steps, collected with the same policy weights
kind: multi_sync
workers: 2
