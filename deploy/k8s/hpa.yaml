# Requests are CPU-bound (the networks, skinning, GLB encoding), so CPU tracks load.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dspp-humans
  labels:
    app.kubernetes.io/name: dspp-humans
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: dspp-humans
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
