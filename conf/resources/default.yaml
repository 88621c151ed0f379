# What a job runs on (gwcnn_repro.train.config.ResourcesConfig); never part of the run hash, so
# changing any of these reruns nothing.
n_jobs: 1            # preprocessing workers per job (the launcher runs 2 jobs at once)
torch_threads: 1     # torch threads per job; null leaves torch's default
device: cpu          # cpu, cuda or cuda:N for the GW solves and the networks
progress: false      # tqdm bars
