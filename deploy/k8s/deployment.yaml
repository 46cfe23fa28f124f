# The service is stateless (the bundle is baked into the image, requests share nothing), so it
# scales by replicas: one server process per pod, the HorizontalPodAutoscaler adds pods.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dspp-humans
  labels:
    app.kubernetes.io/name: dspp-humans
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: dspp-humans
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dspp-humans
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      terminationGracePeriodSeconds: 30
      containers:
        - name: dspp
          image: dspp-humans:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: DSPP_HOST
              value: 0.0.0.0
            - name: DSPP_PORT
              value: "8000"
            - name: DSPP_WORKERS
              value: "1"
            - name: DSPP_TORCH_THREADS
              value: "1"
            # No proxy is believed by default: the rate limit and the log use the peer
            # address. Behind an Ingress, name its controller's pod network (for example
            # "10.244.0.0/16"), so that X-Forwarded-For gives the client's address.
            - name: DSPP_TRUSTED_PROXIES
              value: ""
          resources:
            requests:
              cpu: "1"
              memory: 768Mi
            limits:
              memory: 1536Mi
          # /readyz is 503 until the bundle is loaded and warmed up: no traffic before that.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            initialDelaySeconds: 5
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 3
          # /healthz answers as soon as the process runs, so a slow load does not restart it.
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            initialDelaySeconds: 10
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        # Writable /tmp under the read-only root: the metrics files when DSPP_WORKERS > 1, and the
        # compiled kernels' cache (NUMBA_CACHE_DIR).
        - name: tmp
          emptyDir: {}
