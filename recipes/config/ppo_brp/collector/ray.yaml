# torchrl.collectors.distributed.RayCollector: collector.workers Ray actors, each stepping env.num_envs courses.
# collector.ray_address=null starts a local Ray instance; =auto joins the cluster this machine belongs to.
kind: ray
workers: 2
