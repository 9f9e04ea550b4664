# A voluntary disruption (a node drain) leaves at least one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: eapshape
  labels:
    app.kubernetes.io/name: eapshape
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: eapshape
