# Kubernetes: a weekly Experiment 1 rerun with KubeRay's RayCronJob (alpha: KubeRay >= 1.8 as written;
# 1.6 and 1.7 take the RayJob fields directly under jobTemplate, without its `spec:` level). The
# operator must run with the feature gate on: --feature-gates=RayCronJob=true.
#   kubectl apply -f schedule/raycronjob.yaml
# The image must contain this repository installed (pip install -e .) at /app; /shared must be a
# volume every pod mounts (data root, reused across runs: finished stages are not recomputed). Images
# rarely hold .git: set PHYSCENE_GIT_COMMIT (and PHYSCENE_GIT_DIRTY) in the image, e.g. from a build
# argument, so that each run's MLflow tags name the code that ran. The claim physcene-shared must be
# ReadWriteMany (head and workers mount it at once). The schedule is in timeZone (UTC here; left out,
# it would be the operator's local time zone). authOptions (KubeRay >= 1.5.1, Ray >= 2.52) has the operator make a
# token and give it to every Ray container, for heads that ask for one.
# Its shape follows KubeRay's RayCronJob documentation (jobTemplate.spec, which 1.8 requires; timeZone),
# read on 2026-12-19; not run against a real KubeRay here: check it with kubectl apply --dry-run=server -f.
apiVersion: ray.io/v1
kind: RayCronJob
metadata:
  name: physcene-grid-sweep
spec:
  schedule: "0 3 * * 1"
  timeZone: "UTC"
  jobTemplate:
    spec:
      entrypoint: >-
        python /app/flows/grid_sweep.py profile=paper ray.address=auto data_root=/shared/physcene
        tracking.uri=http://mlflow.mlflow.svc:5000 tracking.scheduled=true
      shutdownAfterJobFinishes: true
      ttlSecondsAfterFinished: 3600
      rayClusterSpec:
        rayVersion: "2.60.0"
        authOptions: {mode: token}
        headGroupSpec:
          rayStartParams: {}
          template:
            spec:
              containers:
                - name: ray-head
                  image: registry.example.org/physcene:latest
                  resources: {limits: {cpu: "2", memory: 8Gi}}
                  volumeMounts: [{name: shared, mountPath: /shared}]
              volumes:
                - name: shared
                  persistentVolumeClaim: {claimName: physcene-shared}
        workerGroupSpecs:
          - groupName: cpu
            replicas: 8
            minReplicas: 1
            maxReplicas: 16
            rayStartParams: {}
            template:
              spec:
                containers:
                  - name: ray-worker
                    image: registry.example.org/physcene:latest
                    resources: {limits: {cpu: "8", memory: 16Gi}}
                    volumeMounts: [{name: shared, mountPath: /shared}]
                volumes:
                  - name: shared
                    persistentVolumeClaim: {claimName: physcene-shared}
