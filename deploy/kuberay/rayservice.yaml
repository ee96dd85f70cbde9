# gsplatloc's service on Kubernetes with KubeRay (docs/service.md#scaling-out).
#
#   kubectl apply -f deploy/kuberay/rayservice.yaml
#   kubectl port-forward svc/gsplatloc-serve-svc 8000   # then http://127.0.0.1:8000/v1/health
#
# The image is yours: a Ray 2.60 image with `pip install 'gsplatloc[ray]'` (the version
# on the head and the workers must match). The map folder (map.ply, map.json) is read by
# every replica from the volume mounted at /maps. Each replica reserves `num_cpus` CPUs
# and runs that many torch threads (`threads`); Serve scales the replicas between
# min_replicas and max_replicas on the requests each one has running or waiting.
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: gsplatloc
spec:
  serveConfigV2: |
    proxy_location: EveryNode
    http_options:
      host: 0.0.0.0
      port: 8000
    applications:
      - name: gsplatloc
        route_prefix: /
        import_path: gsplatloc.distributed.replica:build_app
        args:
          map: /maps/room
          threads: 2
          variant: base
          max_queue: 8
        deployments:
          - name: LocalizerReplica
            max_ongoing_requests: 10
            autoscaling_config:
              min_replicas: 1
              initial_replicas: 1
              max_replicas: 8
              target_ongoing_requests: 2
            ray_actor_options:
              num_cpus: 2
              runtime_env:
                env_vars:
                  OMP_NUM_THREADS: "2"
                  MKL_NUM_THREADS: "2"
                  OPENBLAS_NUM_THREADS: "2"
  rayClusterConfig:
    rayVersion: "2.60.1"
    enableInTreeAutoscaling: true
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"  # the head runs Serve's controller and proxy, no replicas
      template:
        spec:
          containers:
            - name: ray-head
              image: registry.example.com/gsplatloc:1.0.0-ray2.60.1
              resources:
                requests: {cpu: "2", memory: 4Gi}
                limits: {cpu: "2", memory: 4Gi}
              ports:
                - {containerPort: 6379, name: gcs}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
                - {containerPort: 8000, name: serve}
              volumeMounts:
                - {name: maps, mountPath: /maps, readOnly: true}
          volumes:
            - name: maps
              persistentVolumeClaim: {claimName: gsplatloc-maps, readOnly: true}
    workerGroupSpecs:
      - groupName: cpu
        replicas: 1
        minReplicas: 1
        maxReplicas: 4
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: registry.example.com/gsplatloc:1.0.0-ray2.60.1
                resources:
                  # two replicas of 2 threads; a replica of a 60k-80k Gaussian map holds about
                  # 0.6 GB (docs/service.md#scaling-out); the rest is headroom
                  requests: {cpu: "4", memory: 4Gi}
                  limits: {cpu: "4", memory: 4Gi}
                volumeMounts:
                  - {name: maps, mountPath: /maps, readOnly: true}
            volumes:
              - name: maps
                persistentVolumeClaim: {claimName: gsplatloc-maps, readOnly: true}
