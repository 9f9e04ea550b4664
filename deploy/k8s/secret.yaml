# The one secret: the database URL (its password). Nothing else the service
# reads is secret. Replace the placeholder, or create it from the command line:
#   kubectl create secret generic eapshape-database \
#     --from-literal=DATABASE_URL=postgres://eapshape:PASSWORD@postgres:5432/eapshape
apiVersion: v1
kind: Secret
metadata:
  name: eapshape-database
  labels:
    app.kubernetes.io/name: eapshape
type: Opaque
stringData:
  DATABASE_URL: postgres://eapshape:CHANGE-ME@postgres:5432/eapshape
