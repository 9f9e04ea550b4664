# Replicas sharing one PostgreSQL database, and so one job queue: a job
# submitted to any of them is solved by the workers of all. A replica that
# dies holding a job loses its lease, and another takes the job over.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: eapshape
  labels:
    app.kubernetes.io/name: eapshape
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: eapshape
  template:
    metadata:
      labels:
        app.kubernetes.io/name: eapshape
    spec:
      # On SIGTERM running jobs get EAPSHAPE_GRACE_S (30 s) and open requests
      # up to 10 s more; the kubelet must wait longer than both.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: eapshape
          image: eapshape:0.1.0
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8080
            - name: grpc
              containerPort: 50051
          env:
            - name: EAPSHAPE_HTTP_ADDR
              value: "0.0.0.0:8080"
            - name: EAPSHAPE_GRPC_ADDR
              value: "0.0.0.0:50051"
            - name: EAPSHAPE_GRACE_S
              value: "30"
            - name: EAPSHAPE_LEASE_S
              value: "15"
            - name: EAPSHAPE_QUEUE_LIMIT
              value: "10000"
            - name: RUST_LOG
              value: info
            - name: DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: eapshape-database
                  key: DATABASE_URL
          # /healthz: the process answers. /readyz: it also reaches its
          # database and every worker is alive (503 while shutting down).
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
