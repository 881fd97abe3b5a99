#!/usr/bin/env bash
# Make the certificates for tvc's Zenoh roles (docs/security.md): a CA, and certificates signed by it for
# the router, the driver, an operator and a monitor. The role is the certificate's common name, which the
# router's access control (config/zenoh-router-roles.json5) matches with `cert_common_names`.
#
#   config/zenoh-certs.sh OUT_DIR [ROUTER_NAME]
#
# OUT_DIR gets ca.pem (and ca.key: keep it off the vehicle), router.{pem,key}, driver.{pem,key},
# operator.{pem,key}, monitor.{pem,key}, and, for the tests' negative case, a second CA (other-ca.{pem,key})
# and `intruder.{pem,key}`: an "operator" certificate that CA signed. ROUTER_NAME (default localhost) goes
# into the router's subjectAltName with IP:127.0.0.1; clients verify it (verify_name_on_connect).
# Common names: tvc-router, tvc-driver, tvc-operator, tvc-monitor (override with TVC_CN_PREFIX=... for
# a second vehicle on the same network). Keys are ECDSA P-256, valid for DAYS (default 825) days.
set -euo pipefail
out=${1:?usage: zenoh-certs.sh OUT_DIR [ROUTER_NAME]}
router_name=${2:-localhost}
days=${DAYS:-825}
prefix=${TVC_CN_PREFIX:-tvc}
mkdir -p "$out"
cd "$out"
umask 077

ca() {  # name CN
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days "$days" -subj "/CN=$2" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -keyout "$1.key" -out "$1.pem" 2>/dev/null
}

leaf() {  # name CN CA SAN
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$2" \
    -keyout "$1.key" -out "$1.csr" 2>/dev/null
  printf 'subjectAltName=%s\nbasicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n' \
    "$4" >"$1.ext"
  openssl x509 -req -in "$1.csr" -CA "$3.pem" -CAkey "$3.key" -CAcreateserial -days "$days" -extfile "$1.ext" \
    -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}

ca ca "$prefix-zenoh-ca"
leaf router "$prefix-router" ca "IP:127.0.0.1,DNS:$router_name"
for role in driver operator monitor; do
  leaf "$role" "$prefix-$role" ca "DNS:$prefix-$role"
done
ca other-ca "$prefix-other-ca"
leaf intruder "$prefix-operator" other-ca "DNS:$prefix-operator"
rm -f ./*.srl
chmod 0644 ./*.pem
echo "certificates in $out: ca router driver operator monitor (other-ca intruder: for tests)"
