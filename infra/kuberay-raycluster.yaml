# KubeRay RayCluster for the flows' Ray tasks (kubectl apply -f infra/kuberay-raycluster.yaml, KubeRay operator
# installed). Point `medpnet serve --ray-address ray://medpnet-head-svc:10001` (or RAY_ADDRESS) at it.
# /data must be a ReadWriteMany volume (NFS, CephFS, EFS): every node reads the inbox and writes the archive.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: medpnet
  labels:
    app: medpnet
spec:
  rayVersion: "2.61.0"
  # Token authentication (Ray 2.61 requires it; KubeRay >= 1.6 sets RAY_AUTH_MODE and RAY_AUTH_TOKEN in every Ray
  # container from this Secret, key auth_token). The driver outside the cluster (`medpnet serve`) takes the same
  # token: kubectl create secret generic medpnet-ray-token --from-literal=auth_token="$RAY_AUTH_TOKEN"
  authOptions:
    mode: token
    secretName: medpnet-ray-token
  enableInTreeAutoscaling: true
  headGroupSpec:
    rayStartParams:
      num-cpus: "0"
      dashboard-host: "0.0.0.0"
    template:
      spec:
        containers:
          - name: ray-head
            image: medpnet-worker:0.1.0
            ports:
              - containerPort: 6379
                name: gcs
              - containerPort: 8265
                name: dashboard
              - containerPort: 10001
                name: client
            env: &env
              - name: PREFECT_API_URL
                value: http://prefect-server.medpnet.svc:4200/api
              - name: PREFECT_SERVER_ANALYTICS_ENABLED
                value: "false"
              - name: MEDPNET_WORKDIR
                value: /data
            resources:
              requests: {cpu: "1", memory: 4Gi}
              limits: {cpu: "2", memory: 4Gi}
            volumeMounts: &mounts
              - name: medpnet-data
                mountPath: /data
        volumes: &volumes
          - name: medpnet-data
            persistentVolumeClaim:
              claimName: medpnet-data
  workerGroupSpecs:
    - groupName: cpu
      replicas: 2
      minReplicas: 1
      maxReplicas: 16
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: medpnet-worker:0.1.0
              env: *env
              # A pair's ICP and NDT run at once: 2+ CPUs per worker pod keeps a pair on one node.
              resources:
                requests: {cpu: "4", memory: 8Gi}
                limits: {cpu: "4", memory: 8Gi}
              volumeMounts: *mounts
          volumes: *volumes
