# floorloc replicas. Each pod keeps the tokens of the floorplans it serves
# warm in memory; the gateway (gateway.yaml) hashes on the building id so a
# building's traffic stays on few pods. /var/lib/floorloc must be shared by
# all replicas (a ReadWriteMany volume) so every pod sees every floorplan.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: floorloc
  labels: {app: floorloc}
spec:
  replicas: 3
  selector:
    matchLabels: {app: floorloc}
  template:
    metadata:
      labels: {app: floorloc}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
    spec:
      # Longer than --shutdown-grace-secs, so the drain finishes first.
      terminationGracePeriodSeconds: 30
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: floorloc
          image: floorloc:latest
          args: ["serve"]
          env:
            - {name: FLOORLOC_WORKERS, value: "4"}
            - {name: FLOORLOC_SHUTDOWN_GRACE_SECS, value: "20"}
            # Replicas share the data volume: pick up each other's floorplans.
            - {name: FLOORLOC_INDEX_REFRESH_SECS, value: "10"}
            - {name: FLOORLOC_AUTH_TOKENS_FILE, value: /etc/floorloc/tokens}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9464}
          resources:
            requests: {cpu: "4", memory: 2Gi}
            limits: {memory: 4Gi}
          # NOT_SERVING until the model has run once and tokens are loaded.
          startupProbe:
            grpc: {port: 50051}
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc: {port: 50051}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            periodSeconds: 10
            failureThreshold: 6
          volumeMounts:
            - {name: data, mountPath: /var/lib/floorloc}
            - {name: tokens, mountPath: /etc/floorloc, readOnly: true}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: floorloc-data}
        - name: tokens
          secret: {secretName: floorloc-tokens}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: floorloc-data
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests: {storage: 20Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: floorloc
  labels: {app: floorloc}
spec:
  # Headless: the gateway balances per request, not per connection.
  clusterIP: None
  selector: {app: floorloc}
  ports:
    - {name: grpc, port: 50051, appProtocol: kubernetes.io/h2c}
    - {name: metrics, port: 9464}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: floorloc
spec:
  minAvailable: 2
  selector:
    matchLabels: {app: floorloc}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: floorloc
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: floorloc}
  minReplicas: 3
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
