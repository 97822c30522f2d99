apiVersion: v1
kind: Service
metadata:
  name: rlattack
  labels:
    app.kubernetes.io/name: rlattack
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: rlattack
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
