# One `broncho train` on NUM_PROCESSES pods, one JAX process per pod, as a Kubernetes JobSet.
#
# Rendered per run by `broncho sweep --backend k8s ...`, or by hand (each dollar-brace field is an
# environment variable):
#   export JOB_NAME=broncho-reactive IMAGE=registry/broncho-jax:latest NUM_PROCESSES=2 GPUS_PER_POD=8 \
#          PVC=broncho-runs DATA_PVC=broncho-data \
#          TRAIN_ARGS='["train", "--config", "experiments/reactive.py:paper", "--workdir", "runs/reactive_paper"]'
#   envsubst < launch/k8s/jobset.yaml | kubectl apply -f -
#
# Needs the JobSet controller (jobset.x-k8s.io). Its replicated job is an Indexed Job, and with
# network.enableDNSHostnames JobSet creates the headless Service named by `subdomain`, through which pod
# <jobset>-<replicatedJob>-<jobIndex>-<podIndex>.<subdomain> resolves. Process 0's pod is the JAX coordinator;
# the process id is the pod's completion index (downward API), so the coordinator address, the process count
# and the id arrive as JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, which
# broncho_jax.train.distributed hands to jax.distributed.initialize. No Kubernetes API access (and no
# `kubernetes` Python package) is needed inside the pods.
# The image holds the repository at /workspace (experiments/ included) with broncho-jax installed.
apiVersion: jobset.x-k8s.io/v1alpha2
kind: JobSet
metadata:
  name: ${JOB_NAME}
  labels:
    app.kubernetes.io/name: broncho-jax
spec:
  network:
    enableDNSHostnames: true
    subdomain: ${JOB_NAME}
    # Workers resolve the coordinator while it is still starting; without this its DNS record waits for Ready.
    publishNotReadyAddresses: true
  failurePolicy:
    # A lost pod restarts the whole set (a collective cannot continue without it); training resumes from the
    # last checkpoint in the work directory.
    maxRestarts: 3
  replicatedJobs:
  - name: workers
    replicas: 1
    template:
      spec:
        completionMode: Indexed
        completions: ${NUM_PROCESSES}
        parallelism: ${NUM_PROCESSES}
        backoffLimit: 0
        template:
          spec:
            restartPolicy: Never
            containers:
            - name: train
              image: ${IMAGE}
              workingDir: /workspace
              command: ["broncho"]
              args: ${TRAIN_ARGS}
              env:
              - name: JAX_COORDINATOR_ADDRESS
                value: "${JOB_NAME}-workers-0-0.${JOB_NAME}:8476"
              - name: JAX_NUM_PROCESSES
                value: "${NUM_PROCESSES}"
              - name: JAX_PROCESS_ID
                valueFrom:
                  fieldRef:
                    # The same number the Job controller exports as JOB_COMPLETION_INDEX.
                    fieldPath: "metadata.annotations['batch.kubernetes.io/job-completion-index']"
              ports:
              - name: coordinator
                containerPort: 8476
              resources:
                limits:
                  nvidia.com/gpu: ${GPUS_PER_POD}
              volumeMounts:
              - name: runs
                mountPath: /workspace/runs
              - name: data
                mountPath: /workspace/data
            volumes:
            - name: runs
              persistentVolumeClaim:
                claimName: ${PVC}
            - name: data
              persistentVolumeClaim:
                claimName: ${DATA_PVC}
