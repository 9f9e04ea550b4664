# HTTP and gRPC on their own ports and Services, so each can have its own
# load balancing (gRPC keeps long-lived HTTP/2 connections).
apiVersion: v1
kind: Service
metadata:
  name: eapshape-http
  labels:
    app.kubernetes.io/name: eapshape
spec:
  selector:
    app.kubernetes.io/name: eapshape
  ports:
    - name: http
      port: 8080
      targetPort: http
---
apiVersion: v1
kind: Service
metadata:
  name: eapshape-grpc
  labels:
    app.kubernetes.io/name: eapshape
spec:
  selector:
    app.kubernetes.io/name: eapshape
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
