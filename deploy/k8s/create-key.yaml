# Makes the first API key, once, before the Deployment can start: a server
# listening beyond loopback with no key refuses to run open. The key is
# printed once, on the last line of the log, and stored only as a hash:
#
#   kubectl apply -f deploy/k8s/secret.yaml -f deploy/k8s/create-key.yaml
#   kubectl wait --for=condition=complete job/eapshape-create-key
#   kubectl logs job/eapshape-create-key | tail -n 1
#   kubectl delete job eapshape-create-key
#
# More keys (one tenant per lab), listing and revoking: the same command
# with `keys create --tenant NAME`, `keys list`, `keys revoke ID`.
apiVersion: batch/v1
kind: Job
metadata:
  name: eapshape-create-key
  labels:
    app.kubernetes.io/name: eapshape-keys
spec:
  backoffLimit: 2
  template:
    metadata:
      labels:
        app.kubernetes.io/name: eapshape-keys
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: keys
          image: eapshape:0.1.0
          args: ["keys", "create", "--tenant", "lab"]
          env:
            - name: DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: eapshape-database
                  key: DATABASE_URL
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
