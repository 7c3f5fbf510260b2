# KubeRay RayJob: a RayCluster (1 head + a CPU worker group) is created, the TimelyDAgger quickstart campaign is
# submitted to it as a Ray job, and the cluster is deleted when the job ends. Results go to a PVC at /data.
#
# NOT VERIFIED here (no Kubernetes at hand): only parsed as YAML and checked field by field by
# tests/integration/test_deploy.py. Needs KubeRay >= 1.5.1 (token auth in RayJob), >= 1.6 for authOptions.secretName.
#
# Before `kubectl apply -f deploy/rayjob.yaml`:
#   1. an image with the repo at /app and its venv (see deploy/README.md): replace REGISTRY/tdagger-dist:0.1.0
#   2. the token Secret (never commit a token):
#        kubectl create secret generic tdagger-ray-token \
#          --from-literal=auth_token="$(python -c 'import secrets; print(secrets.token_hex(32))')"
#      Ray 2.61 runs with token authentication ON by default (RAY_AUTH_MODE=token); authOptions below makes
#      KubeRay put RAY_AUTH_MODE=token and RAY_AUTH_TOKEN (from this Secret) into every Ray container and the
#      submitter. Without secretName (KubeRay 1.5.x) KubeRay generates a Secret per RayCluster (key auth_token).
#   3. a StorageClass offering ReadWriteMany (NFS, CephFS, Filestore, EFS...): replace STORAGE_CLASS.
# Then: kubectl get rayjob tdagger-quickstart; kubectl logs -f job/tdagger-quickstart (the submitter streams the
# job's logs); dashboard: kubectl port-forward svc/<raycluster>-head-svc 8265:8265 and open http://127.0.0.1:8265
# (paste the token: kubectl get secret tdagger-ray-token -o jsonpath='{.data.auth_token}' | base64 -d).
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: tdagger-data
spec:
  accessModes: [ReadWriteMany]          # head and workers mount it at once
  storageClassName: STORAGE_CLASS
  resources:
    requests:
      storage: 20Gi
---
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: tdagger-quickstart
spec:
  # K8sJobMode (default): a submitter Job runs `ray job submit` with the same image; KubeRay gives it the token.
  submissionMode: K8sJobMode
  entrypoint: tdagger campaign --config configs/quickstart.yaml --run-dir /data/runs/quickstart
  # The repo inside the image is the job's working dir (uploaded from the submitter pod, as deploy/submit.sh does
  # locally). No pip: the image already holds the package. The run dir is on the PVC, outside the working dir.
  runtimeEnvYAML: |
    working_dir: /app
    excludes: [".venv", ".git", "runs", "wandb", "__pycache__", "*.egg-info"]
    env_vars:
      MS_SKIP_ASSET_DOWNLOAD_PROMPT: "1"
      HF_HUB_OFFLINE: "1"
      WANDB_MODE: "offline"
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600          # keep the cluster 10 min after the end, for its logs
  activeDeadlineSeconds: 86400
  rayClusterSpec:
    rayVersion: "2.61.0"                # must match the ray in the image
    authOptions:
      mode: token                       # never "disabled"
      secretName: tdagger-ray-token     # KubeRay >= 1.6; remove on 1.5.x to let KubeRay generate one
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"                   # the head runs the driver and the GCS; collectors go to the workers
      template:
        spec:
          containers:
            - name: ray-head
              image: REGISTRY/tdagger-dist:0.1.0
              env:
                - name: WANDB_MODE
                  value: offline
                - name: MS_SKIP_ASSET_DOWNLOAD_PROMPT
                  value: "1"
                - name: HF_HUB_OFFLINE
                  value: "1"
              ports:
                - containerPort: 6379
                  name: gcs-server
                - containerPort: 8265
                  name: dashboard
                - containerPort: 10001
                  name: client
              resources:
                requests:
                  cpu: "2"
                  memory: 8Gi
                limits:
                  cpu: "2"
                  memory: 8Gi
              volumeMounts:
                - name: data
                  mountPath: /data
          volumes:
            - name: data
              persistentVolumeClaim:
                claimName: tdagger-data
    workerGroupSpecs:
      - groupName: cpu-workers
        replicas: 2
        minReplicas: 2
        maxReplicas: 2
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: REGISTRY/tdagger-dist:0.1.0
                env:
                  - name: WANDB_MODE
                    value: offline
                  - name: MS_SKIP_ASSET_DOWNLOAD_PROMPT
                    value: "1"
                  - name: HF_HUB_OFFLINE
                    value: "1"
                resources:
                  requests:
                    cpu: "2"
                    memory: 8Gi
                  limits:
                    cpu: "2"
                    memory: 8Gi
                volumeMounts:
                  - name: data
                    mountPath: /data
            volumes:
              - name: data
                persistentVolumeClaim:
                  claimName: tdagger-data
