apiVersion: v1
kind: Service
metadata:
  name: dspp-humans
  labels:
    app.kubernetes.io/name: dspp-humans
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: dspp-humans
  ports:
    - name: http
      port: 80
      targetPort: http
